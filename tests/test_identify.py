"""Identification of heat-release parameters on plant-generated motored cycles
(Publ. 6 Secs. 4-6): recovery of the identifiable parameters, the ambiguities as
near-singular Hessians, averaging over cycles, the elimination procedure, CLI."""

import json
from dataclasses import replace

import numpy as np
import pytest

import ionspark.cli
from plant import identify as idm
from plant.engine import EngineConfig
from plant.heat_release import measured_plant_trace

BASE = EngineConfig.from_preset("table3")
TRUE_GAMMA300 = 1.36  # the engine differs from the preset (1.34) the fit starts from
TRUE_THETA0 = 0.5
# Tolerances with the plant's sensor chain (0.2 bar offset spread, 0.01 bar noise,
# charge leakage tau_c = 2.2 s) and a static sensor model in the fit (Publ. 6 eq. 8),
# gain known; and with the leakage modelled (eq. 9, tau_c known).
TOL_STATIC = {"gamma300": 0.008, "theta0_deg": 0.15, "p0_pa": 2000.0, "pivc_pa": 1000.0}
TOL_DYNAMIC = {"gamma300": 0.004, "theta0_deg": 0.03, "p0_pa": 1000.0, "pivc_pa": 500.0}
BASE3 = ("gamma300", "theta0_deg", "p0_pa")


def engine(rpm=2300.0, map_kpa=50.0):
    cfg = BASE.with_operating_point(rpm, map_kpa)
    return replace(cfg, heat_release=replace(cfg.heat_release, gamma300=TRUE_GAMMA300))


def measurements(cfg, n, seed0=0):
    return [measured_plant_trace(cfg, None, np.random.default_rng(seed0 + k),
                                 theta0_deg=TRUE_THETA0) for k in range(n)]


def model(cfg, tau=None):
    """What the analyst knows: the preset's constants (gamma300 1.34), not the engine's."""
    return idm.MotoredModel(cfg.geometry, BASE.cycle_heat_release(), cfg.operating_point.rpm,
                            tau_c_s=tau)


def errors(fit, m, cfg):
    truth = {"gamma300": TRUE_GAMMA300, "theta0_deg": TRUE_THETA0, "p0_pa": m.offset_pa,
             "pivc_pa": cfg.cycle_heat_release().p_ivc_pa}
    return {n: fit.estimates[n] - truth[n] for n in idm.IDENTIFIABLE}


@pytest.fixture(scope="module")
def nominal():
    cfg = engine()
    return cfg, measurements(cfg, 5)


@pytest.mark.parametrize(("rpm", "map_kpa"), [(2300.0, 50.0), (800.0, 50.0), (3000.0, 80.0)])
def test_identifiable_parameters_are_recovered_with_the_gain_known(rpm, map_kpa):
    cfg = engine(rpm, map_kpa)
    for m in measurements(cfg, 3, seed0=10):
        for tau, tol in ((None, TOL_STATIC), (2.2, TOL_DYNAMIC)):
            fit = idm.fit(model(cfg, tau), m.trace, idm.IDENTIFIABLE)
            err = errors(fit, m, cfg)
            assert all(abs(err[n]) < tol[n] for n in tol), (rpm, tau, err)
            assert fit.status > 0 and fit.rcond > 1e-6  # well posed (Publ. 6 Sec. 6)


def test_several_cycles_are_averaged(nominal):
    """Publ. 6 Sec. 5.5: estimate per cycle, then average; the spread is reported."""
    cfg, ms = nominal
    ident = idm.identify(model(cfg, 2.2), [m.trace for m in ms], idm.IDENTIFIABLE)
    assert len(ident.fits) == 5
    assert abs(ident.estimates["gamma300"] - TRUE_GAMMA300) < 0.002
    assert abs(ident.estimates["theta0_deg"] - TRUE_THETA0) < 0.01
    assert 0.0 < ident.std["theta0_deg"] < 0.02
    # the offset is new every cycle (Publ. 6 Sec. 3.5): each cycle's own is found
    for f, m in zip(ident.fits, ms, strict=True):
        assert abs(f.estimates["p0_pa"] - m.offset_pa) < TOL_DYNAMIC["p0_pa"]
    assert ident.rcond > 1e-6
    d = ident.to_dict()
    assert d.keys() >= {"estimates", "loss", "rcond", "weakest_eigenvector", "per_cycle"}


def _rcond(m, cfg, free):
    return idm.fit(model(cfg), m.trace, free)


def _top(weakest, k=2):
    return {n for n, _ in sorted(weakest.items(), key=lambda kv: -abs(kv[1]))[:k]}


def test_gain_and_ivc_pressure_are_ambiguous(nominal):
    """Publ. 6 Sec. 5.1: C and p_ivc scale the pressure alike; with both free the
    Hessian is near singular, its weakest eigenvector made of the two."""
    cfg, ms = nominal
    pivc = _rcond(ms[0], cfg, BASE3 + ("pivc_pa",))
    gain = _rcond(ms[0], cfg, BASE3 + ("gain",))
    both = _rcond(ms[0], cfg, BASE3 + ("pivc_pa", "gain"))
    assert both.rcond < 1e-3 * min(pivc.rcond, gain.rcond)
    assert both.rcond < 1e-8
    assert _top(both.weakest) == {"gain", "pivc_pa"}


def test_ivc_temperature_wall_temperature_and_c1_are_ambiguous(nominal):
    """Publ. 6 Sec. 5.1: T_ivc scales T, and T_w and C1 can follow. In this model
    (motored gamma slope b = -2.5e-4, little heat transfer at 2300 rpm) the pair
    T_ivc-T_w is the sharp one; C1 alone is already weakly determined."""
    cfg, ms = nominal
    ident = idm.IDENTIFIABLE
    base = _rcond(ms[0], cfg, ident).rcond
    tivc = _rcond(ms[0], cfg, ident + ("tivc_k",))
    tw = _rcond(ms[0], cfg, ident + ("tw_k",))
    pair = _rcond(ms[0], cfg, ident + ("tivc_k", "tw_k"))
    assert pair.rcond < 0.05 * min(tivc.rcond, tw.rcond)
    assert _top(pair.weakest) == {"tivc_k", "tw_k"}
    three = _rcond(ms[0], cfg, ident + ("c1", "tivc_k", "tw_k"))
    assert three.rcond < 0.02 * base and three.rcond <= pair.rcond
    share = sum(three.weakest[n] ** 2 for n in ("c1", "tivc_k", "tw_k"))
    assert share > 0.9  # the weakest direction lives in the three


def test_systematic_elimination_reproduces_the_thesis(nominal):
    """Publ. 6 Sec. 4.3 with all ten parameters: C goes first (with p_ivc the
    weakest pair, kappa^-1 at machine-precision level), the loss mechanisms next,
    then p0, T_w, theta0, V_c, p_ivc and gamma300 last as in Sec. 5.1; kappa^-1
    grows as parameters leave."""
    cfg, ms = nominal
    steps = idm.systematic(model(cfg), [ms[0].trace])
    assert [len(s.free) for s in steps] == list(range(10, 0, -1))
    assert steps[0].removed == "gain" and steps[0].rcond < 1e-15
    assert _top(steps[0].identification.weakest) <= {"gain", "pivc_pa", "c1"}
    # then the loss mechanisms (thesis: T_ivc, V_cr, C1), then its tail order exactly
    assert {s.removed for s in steps[1:4]} <= {"vcr_m3", "tivc_k", "c1", "tw_k"}
    assert [s.removed for s in steps[6:]] == ["theta0_deg", "vc_m3", "pivc_pa", None]
    assert steps[-1].free == ("gamma300",)
    rconds = [s.rcond for s in steps]
    assert rconds[0] < rconds[1] < 1e-8 < rconds[4] < rconds[-1] == 1.0
    assert steps[-1].loss > steps[0].loss


def test_heat_release_residual():
    """Publ. 6 eq. 11: a motored cycle's heat release should be zero. It finds the
    identifiable parameters too (looser: it needs dp/dtheta of the noisy trace,
    Sec. 5.6), and p_ivc is not one of its parameters."""
    cfg = engine()
    m = measurements(cfg, 1, seed0=20)[0]
    fit = idm.fit(model(cfg, 2.2), m.trace, BASE3, residual="heat-release")
    assert abs(fit.estimates["gamma300"] - TRUE_GAMMA300) < 0.01
    assert abs(fit.estimates["theta0_deg"] - TRUE_THETA0) < 0.3
    with pytest.raises(ValueError, match="not a parameter of the heat-release residual"):
        idm.fit(model(cfg), m.trace, ("pivc_pa",), residual="heat-release")


def test_hessian_analysis_of_a_known_jacobian():
    rng = np.random.default_rng(0)
    j = rng.standard_normal((50, 3))
    j[:, 2] = j[:, 1] * (1.0 + 1e-7)  # two columns (almost) the same
    rcond, lam, weakest = idm.hessian_analysis(j, ["a", "b", "c"])
    assert rcond < 1e-12 and lam[0] >= lam[-1]
    assert weakest["b"] == pytest.approx(-weakest["c"], rel=1e-4)
    assert abs(weakest["a"]) < 1e-6
    assert idm.choose_removal({"gain": -0.70, "pivc_pa": 0.72, "c1": 0.01}) == "gain"
    assert idm.choose_removal({"tw_k": 0.95, "tivc_k": 0.3}) == "tw_k"


# --- the command line ------------------------------------------------------------------

def write_csv(path, traces):
    lines = ["cycle,crank_angle_deg,pressure_pa"]
    for k, tr in enumerate(traces):
        lines += [f"{k},{th:g},{p:.2f}" for th, p in zip(tr.theta_deg, tr.pressure_pa,
                                                          strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_cli_identify_json_contract(tmp_path, capsys, nominal):
    cfg, ms = nominal
    path = write_csv(tmp_path / "m.csv", [m.trace for m in ms[:2]])
    assert ionspark.cli.main(["identify", "--input", path, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out.keys() >= {"estimates", "loss", "rcond", "weakest_eigenvector"}
    assert set(out["estimates"]) == set(idm.IDENTIFIABLE)
    assert abs(out["estimates"]["theta0_deg"] - TRUE_THETA0) < TOL_STATIC["theta0_deg"]
    assert out["cycles"] == 2 and len(out["per_cycle"]) == 2
    assert ionspark.cli.main(["identify", "--input", path, "--cycles", "0", "--free",
                          "gamma300,theta0_deg,p0_pa,pivc_pa,gain", "--json"]) == 0
    amb = json.loads(capsys.readouterr().out)
    assert amb["rcond"] < 1e-3 * out["rcond"]
    assert ionspark.cli.main(["identify", "--input", path, "--cycles", "0", "--systematic",
                          "--free", "gamma300,theta0_deg,p0_pa,pivc_pa,gain", "--json"]) == 0
    sysout = json.loads(capsys.readouterr().out)
    assert [s["removed"] for s in sysout["steps"]][0] == "gain"
    assert len(sysout["steps"]) == 5
    assert ionspark.cli.main(["identify", "--input", path, "--cycles", "0", "--systematic",
                          "--free", "gamma300,theta0_deg"]) == 0
    text = capsys.readouterr().out
    assert "rcond" in text and "theta0_deg" in text


@pytest.mark.parametrize(("extra", "needle"), [
    (["--free", "gamma300,bogus"], "bogus"),
    (["--free", "pivc_pa", "--residual", "heat-release"], "not a parameter"),
    (["--set", "gain"], "NAME=VALUE"),
    (["--set", "gain=abc"], "gain"),
    (["--free", "gamma300,gamma300"], "twice"),
    (["--step-deg", "5"], "step"),
])
def test_cli_identify_errors_are_one_line(tmp_path, capsys, nominal, extra, needle):
    path = write_csv(tmp_path / "m.csv", [nominal[1][0].trace])
    assert ionspark.cli.main(["identify", "--input", path, *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err
