"""The plant's fused per-cycle kernels equal the straightforward numpy chain, bit for bit.

The closed loop's speed comes from doing the DAQ chain in one numba call
(plant.measurement._daq_chain) and interpolating with plant.daq.interp_into;
these tests hold them to the definitions they replace on random inputs.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from plant.daq import DAQ_THETA_DEG, interp_into
from plant.engine import EngineConfig, run_cycle
from plant.ion import DEFAULT_ION_PARAMS, IonShape, draw_ion_shape, draw_shape_vector
from plant.measurement import measure_cycle, measure_cycle_reference
from plant.sensors import PressureSensorParams


def _bits_equal(a: np.ndarray, b: np.ndarray) -> bool:
    """Same dtype, shape and bits (so -0.0 != 0.0 and NaN == NaN of the same payload)."""
    a, b = np.ascontiguousarray(a), np.ascontiguousarray(b)
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def test_interp_into_is_numpys_interp_on_random_grids():
    rng = np.random.default_rng(3)
    for k in range(2000):
        n = int(rng.integers(2, 300))
        xp = np.unique(rng.uniform(-150, 150, n) if k % 3 else np.arange(-127.0, -127.0 + n))
        if len(xp) < 2:
            continue
        fp = rng.standard_normal(len(xp)) * 10 ** rng.uniform(-3, 6)
        if k % 7 == 0:
            fp[rng.integers(len(fp))] = np.nan
        if k % 11 == 0:
            fp[rng.integers(len(fp))] = np.inf
        x = np.sort(rng.uniform(-160, 160, int(rng.integers(1, 200))))
        if k % 2:  # trigger angles on the nodes, as the DAQ's are
            x = np.sort(np.concatenate([x, xp[rng.integers(len(xp), size=20)]]))
        if k % 5 == 0:
            rng.shuffle(x)
        if k % 13 == 0:
            x[0] = np.nan
        out = np.empty(len(x))
        interp_into(x, xp, fp, out)
        assert _bits_equal(out, np.interp(x, xp, fp)), k


def _shape_reference(rng: np.random.Generator, p=DEFAULT_ION_PARAMS) -> IonShape:
    """draw_ion_shape as first written: one scalar numpy call per gain."""
    z = rng.standard_normal(3)
    u = rng.random(3)
    z2 = rng.standard_normal(2)
    u2 = rng.random(2)
    z3 = rng.standard_normal(1 + p.noise_lattice_n)
    pos = min(max(float(p.ff_pos_frac_mean + p.ff_pos_frac_sd * z[1]), p.ff_pos_frac_min),
              p.ff_pos_frac_max)
    return IonShape(
        float(np.exp(p.ff_gain_sd_ln * z[0])), pos, float(np.exp(p.ff_width_sd_ln * z[2])),
        bool(u[0] < p.double_prob),
        float(p.double_offset_min + (p.double_offset_max - p.double_offset_min) * u[1]),
        float(p.double_ratio_min + (p.double_ratio_max - p.double_ratio_min) * u[2]),
        float(np.exp(p.pf_gain_sd_ln * z2[0])), float(p.tm_sd_k * z2[1]), float(u2[0]),
        float(0.0 + (p.pf_weak_gain_max - 0.0) * u2[1]),
        float(np.exp(p.ring_gain_sd_ln * z3[0])), z3[1:])


def test_shape_draws_are_the_scalar_formulation():
    a, b, c = (np.random.default_rng(17) for _ in range(3))
    for _ in range(500):
        ref = _shape_reference(a)
        got = draw_ion_shape(b)
        assert got == ref  # every field but the noise (compare=False)
        assert _bits_equal(got.noise, ref.noise)
        sh, noise = draw_shape_vector(c)
        assert sh.tolist() == [float(getattr(ref, f)) for f in (
            "ff_gain", "ff_pos_frac", "ff_width_gain", "second_peak", "second_offset_frac",
            "second_ratio", "pf_gain", "tm_jitter_k", "pf_weak_u", "pf_weak_gain", "ring_gain")]
        assert _bits_equal(noise, ref.noise)


_FIELDS = ("ion_current_ua", "ion_counts", "pressure_measured_pa", "pressure_counts")


@pytest.mark.parametrize("sensor", [None, PressureSensorParams(tau_c_s=None),
                                    PressureSensorParams(gain=0.97, noise_std_pa=0.0)])
def test_fused_chain_is_the_reference_chain(sensor):
    """Random operating points and sparks, misfires with and without a spark."""
    engine = EngineConfig.from_preset("saab")
    pick = np.random.default_rng(5)
    for k in range(60):
        cfg = engine.with_operating_point(float(pick.uniform(800, 6000)),
                                          float(pick.uniform(25, 100)))
        sa = None if k % 10 == 0 else float(pick.uniform(-10, 45))
        cycle = run_cycle(cfg, sa, np.random.default_rng(k))
        burned = k % 7 != 3
        if sa is not None and not burned:  # the plant node's spark that lit nothing
            motored = run_cycle(cfg, None, np.random.default_rng(k))
            cycle = replace(motored, trace=replace(motored.trace, ignition_deg=-sa))
        seed = int(pick.integers(1 << 30))
        got = measure_cycle(cycle, np.random.default_rng(seed), sensor=sensor, burned=burned)
        ref = measure_cycle_reference(cycle, np.random.default_rng(seed), sensor=sensor,
                                      burned=burned)
        for f in _FIELDS:
            assert _bits_equal(getattr(got, f), getattr(ref, f)), (k, f)
        assert _bits_equal(got.theta_deg, DAQ_THETA_DEG)


def test_fused_chain_leaves_the_generator_where_the_reference_does():
    cycle = run_cycle(EngineConfig.from_preset("saab"), 20.0, np.random.default_rng(0))
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    measure_cycle(cycle, a)
    measure_cycle_reference(cycle, b)
    assert a.random() == b.random()


def test_fused_chain_raises_what_the_reference_raises():
    cycle = run_cycle(EngineConfig.from_preset("saab"), 20.0, np.random.default_rng(0))
    tr = cycle.trace
    short = replace(cycle, trace=replace(tr, theta_deg=tr.theta_deg - 100.0))
    with pytest.raises(ValueError, match="outside the trace"):
        measure_cycle(short, np.random.default_rng(0))
    bent = tr.theta_deg.copy()
    bent[-1] += 0.5
    with pytest.raises(ValueError, match="uniform crank-angle grid"):
        measure_cycle(replace(cycle, trace=replace(tr, theta_deg=bent)),
                      np.random.default_rng(0))
    p = tr.pressure_pa.copy()
    p[100] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        measure_cycle(replace(cycle, trace=replace(tr, pressure_pa=p)), np.random.default_rng(0))


def test_run_cycle_is_simulate_cycle_and_describe():
    """run_cycle's per-config setup cache gives what the straightforward composition gives."""
    from plant.combustion import draw_burn_angles, mean_burn_angles
    from plant.descriptors import describe
    from plant.pressure import simulate_pressure_cycle

    engine = EngineConfig.from_preset("saab")
    pick = np.random.default_rng(8)
    for k in range(20):
        cfg = engine.with_operating_point(float(pick.uniform(800, 6000)),
                                          float(pick.uniform(25, 100)))
        sa = None if k % 5 == 0 else float(pick.uniform(-10, 45))
        for _ in range(2):  # the second call hits the cache
            got = run_cycle(cfg, sa, np.random.default_rng(k))
            hr, op = cfg.cycle_heat_release(), cfg.operating_point
            if sa is None:
                tr = simulate_pressure_cycle(cfg.geometry, hr, op.rpm, None)
                dtd = dtb = float("nan")
            else:
                dtd, dtb = mean_burn_angles(cfg.burn, -sa, op.rpm, hr.p_ivc_pa, cfg.environment)
                dtd, dtb = draw_burn_angles(cfg.burn, -sa, dtd, dtb, np.random.default_rng(k))
                tr = simulate_pressure_cycle(cfg.geometry, hr, op.rpm, -sa, dtd, dtb)
            ref = describe(tr, cfg.geometry, cfg.friction, op.map_kpa, dtd, dtb)
            assert repr(got.result) == repr(ref)
            for f in ("pressure_pa", "motored_pressure_pa", "dpdtheta_pa_per_deg",
                      "temperature_k", "gamma", "xb", "work_j", "theta_deg"):
                assert _bits_equal(getattr(got.trace, f), getattr(tr, f)), (k, f)
