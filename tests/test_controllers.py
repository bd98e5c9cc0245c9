"""Host controllers: the thesis law unchanged, and the parts of the others on a
synthetic plant (first order in the spark: PPP = p0 - K * correction + noise,
the correction applied at the next cycle, as the ECU does)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pc_host.controller import (
    CONTROLLERS,
    ControlInput,
    LoopController,
    ThesisController,
    get_controller,
)

K_TRUE = 0.9  # the plant's PPP-to-spark gain at 1500 rpm (the controllers assume 0.8)


def ci(est: float, applied: float, ref: float = 16.0, ok: bool = True, cyl: int = 1,
       cycle: int = 0) -> ControlInput:
    return ControlInput(cyl, cycle, est, ok, ref, applied)


def test_thesis_law_is_the_papers_formula_bit_for_bit():
    rng = np.random.default_rng(0)
    c = get_controller("thesis", 0.1)
    assert isinstance(c, ThesisController)
    for _ in range(200):
        est, applied, ref = rng.uniform(-5, 40), rng.uniform(-15, 15), rng.uniform(10, 22)
        assert c.update(ci(est, applied, ref)) == applied - 0.1 * (ref - est)
        assert c.update(ci(est, applied, ref, ok=False)) == applied
    assert get_controller("thesis").gain == 0.1


def test_thesis_is_stateless_and_order_independent():
    a, b = get_controller("thesis"), get_controller("thesis")
    inputs = [ci(15.0 + i % 7, 0.1 * i, cyl=1 + i % 4) for i in range(20)]
    first = [a.update(u) for u in inputs]
    assert [b.update(u) for u in reversed(inputs)] == first[::-1]


@pytest.mark.parametrize("name", sorted(CONTROLLERS))
def test_every_controller_is_built_by_name_and_checks_its_gain(name):
    assert get_controller(name, 0.1).name == name
    with pytest.raises(ValueError):
        get_controller(name, 0.0)
    with pytest.raises(ValueError):
        get_controller(name, 1.5)


def test_unknown_controller_names_the_known_ones():
    with pytest.raises(ValueError, match="scheduled"):
        get_controller("pid9000")


def simulate(controller, refs, seed=0, noise_deg=2.5, p0=25.0, rate=3.0, clamp=15.0,
             outliers=()) -> np.ndarray:
    """True (noise-free) PPP per cycle of a first-order plant with the ECU's clamp and
    rate limit; the estimate is the PPP plus white noise (and wild values at
    ``outliers``)."""
    rng = np.random.default_rng(seed)
    applied, cmd = 0.0, 0.0
    mean_ppp = []
    for n, ref in enumerate(refs):
        applied = min(max(cmd, applied - rate, -clamp), applied + rate, clamp)
        ppp = p0 - K_TRUE * applied
        est = ppp + noise_deg * rng.standard_normal() + (25.0 if n in outliers else 0.0)
        cmd = controller.update(ci(est, applied, ref, cycle=n))
        mean_ppp.append(ppp)
    return np.array(mean_ppp)


def settle(ppp: np.ndarray, ref: float, start: int, band: float = 1.0, hold: int = 10) -> int:
    inside = np.abs(ppp[start:] - ref) <= band
    return next(k for k in range(len(inside) - hold) if inside[k:k + hold].all())


def test_scheduled_settles_a_reference_step_much_faster_than_the_thesis_law():
    """The plant's gain is 0.9, the controllers assume 0.8: the feed-forward
    overshoots by ~0.75 deg, so the band here is 1.5 deg."""
    refs = [20.0] * 100 + [14.0] * 100
    fast, slow, iae_fast, iae_slow = [], [], [], []
    for seed in range(10):
        ppp_s = simulate(get_controller("scheduled"), refs, seed)
        ppp_t = simulate(get_controller("thesis"), refs, seed)
        fast.append(settle(ppp_s, 14.0, 100, band=1.5))
        slow.append(settle(ppp_t, 14.0, 100, band=1.5))
        iae_fast.append(np.mean(np.abs(ppp_s[100:130] - 14.0)))
        iae_slow.append(np.mean(np.abs(ppp_t[100:130] - 14.0)))
    assert np.mean(slow) > 12  # pole 1 - 0.1 * 0.9: 16 cycles from 6 to 1.5 deg
    assert np.median(fast) <= 3  # feed-forward through the 3 deg/cycle rate limit
    assert np.mean(iae_fast) < np.mean(iae_slow) / 2


def test_scheduled_rejects_a_disturbance_faster_than_the_thesis_law():
    """A step in the plant's offset (water: PPP 5 deg later) is not announced:
    the CUSUM test has to detect it and restart the gain schedule. Measured by
    the mean absolute PPP error over the 40 cycles after the step."""
    def iae(name, seed):
        c = get_controller(name)
        rng = np.random.default_rng(seed)
        applied, cmd, ppp_out = 0.0, 0.0, []
        for n in range(240):
            applied = min(max(cmd, applied - 3.0), applied + 3.0)
            ppp = 16.0 + (5.0 if n >= 200 else 0.0) - K_TRUE * applied
            cmd = c.update(ci(ppp + 2.9 * rng.standard_normal(), applied, 16.0, cycle=n))
            ppp_out.append(ppp)
        return np.mean(np.abs(np.array(ppp_out[200:]) - 16.0))
    fast = np.mean([iae("scheduled", s) for s in range(30)])
    slow = np.mean([iae("thesis", s) for s in range(30)])
    assert fast < 0.9 * slow


def test_steady_state_spark_jitter_of_the_scheduled_controller_stays_below_one_degree():
    c = get_controller("scheduled")
    rng = np.random.default_rng(3)
    applied, sparks = 0.0, []
    for n in range(2000):
        cmd = c.update(ci(16.0 - K_TRUE * applied + 2.9 * rng.standard_normal(), applied,
                          cycle=n))
        applied = min(max(cmd, applied - 3.0), applied + 3.0)
        sparks.append(applied)
    assert np.std(sparks[200:]) < 1.0


def test_outlier_is_ignored_by_robust_but_moves_the_thesis_law():
    for name in ("robust", "scheduled"):
        c = get_controller(name)
        for n in range(10):
            c.update(ci(16.0 + (0.5 if n % 2 else -0.5), 0.0, cycle=n))
        assert c.update(ci(16.0 + 25.0, 0.0, cycle=10)) == 0.0  # wild: no move
        assert c.update(ci(16.5, 0.0, cycle=11)) != 0.0  # the next normal one counts
    assert get_controller("thesis").update(ci(41.0, 0.0)) == pytest.approx(2.5)


def test_spark_moves_of_the_controller_itself_are_not_outliers():
    """The median is kept on est + K * applied: a big correction, and the PPP
    that moves with it, is not mistaken for a wild estimate."""
    c = get_controller("robust")
    for n in range(10):
        c.update(ci(16.0, 0.0, cycle=n))
    # correction +12 deg, PPP 0.8 * 12 = 9.6 deg earlier: consistent
    assert c.update(ci(16.0 - 9.6 - 5.0, 12.0, cycle=10)) != 12.0


def test_a_real_shift_is_followed_after_a_few_rejections():
    c = get_controller("robust")
    for n in range(10):
        c.update(ci(16.0, 0.0, cycle=n))
    outs = [c.update(ci(30.0, 0.0, cycle=10 + n)) for n in range(5)]
    assert outs[:3] == [0.0, 0.0, 0.0]
    assert outs[3] > 0.0  # more advance for a late PPP


def test_state_is_per_cylinder():
    c = get_controller("robust")
    for n in range(10):
        c.update(ci(16.0, 0.0, cyl=1, cycle=n))
    # cylinder 2 has no history: its first late estimate is used, not rejected
    assert c.update(ci(30.0, 0.0, cyl=2)) > 0.0
    assert c.update(ci(30.0, 0.0, cyl=1, cycle=10)) == 0.0
    s = get_controller("scheduled")
    s.update(ci(16.0, 0.0, ref=16.0, cyl=1))
    s.update(ci(16.0, 0.0, ref=16.0, cyl=2))
    step1 = s.update(ci(16.0, 0.0, ref=20.0, cyl=1, cycle=1))
    assert step1 == pytest.approx(-4.0 / 0.8, abs=0.5)  # feed-forward on cylinder 1
    assert s.state(2).ref == 16.0 and not s.state(2).scheduled


def test_feed_forward_is_carried_through_the_rate_limit_but_not_into_a_clamp():
    c = get_controller("scheduled")
    c.update(ci(20.0, 0.0, ref=20.0))
    cmd = c.update(ci(20.0, 0.0, ref=14.0, cycle=1))
    assert cmd == pytest.approx(7.5, abs=0.3)
    # the ECU let 3 deg through: the rest is asked for again
    assert c.update(ci(17.3, 3.0, ref=14.0, cycle=2)) == pytest.approx(7.5, abs=0.6)
    # an ECU stuck at its clamp: after the carry window the command returns to
    # what was applied (the anti-windup of the thesis law)
    outs = [c.update(ci(14.0, 3.0, ref=14.0, cycle=3 + n)) for n in range(20)]
    assert abs(outs[-1] - 3.0) < 1.0


def test_not_ok_estimates_do_not_move_any_controller():
    for name in CONTROLLERS:
        c = get_controller(name)
        assert c.update(ci(math.nan, 1.25, ok=False)) == 1.25
        assert c.update(ci(40.0, 1.25, ok=False)) == 1.25


def test_normalised_is_the_thesis_law_with_c_equal_g_over_k():
    c = get_controller("normalised", 0.08)
    assert isinstance(c, LoopController)
    assert c.update(ci(20.0, 1.0)) == pytest.approx(1.0 - 0.08 / 0.8 * (16.0 - 20.0))


def test_reference_map_lookup_is_bilinear_clamped_and_anchored():
    from pc_host.reference_map import ANCHOR_MAP_KPA, ANCHOR_RPM, MBT_PPP_DEG, RPM
    from pc_host.reference_map import DEFAULT_REFERENCE_MAP as DEFAULT

    assert DEFAULT.lookup(RPM[2], 30.0) == MBT_PPP_DEG[0][2]
    assert DEFAULT.lookup(ANCHOR_RPM, ANCHOR_MAP_KPA) == pytest.approx(16.13)
    assert DEFAULT.shift(ANCHOR_RPM, ANCHOR_MAP_KPA) == 0.0
    mid = DEFAULT.lookup(1250.0, 35.0)
    t = MBT_PPP_DEG
    assert mid == pytest.approx((t[0][0] + t[0][1] + t[1][0] + t[1][1]) / 4)
    assert DEFAULT.lookup(500.0, 10.0) == t[0][0]  # held outside the grid
    assert DEFAULT.lookup(9000.0, 200.0) == t[-1][-1]
    assert DEFAULT.shift(4500.0, 55.0) < -3.0  # the optimum is earlier at speed


def test_reference_map_table_is_the_plants_mbt_ppp():
    from ionspark.studies.reference_map import reference_map_from_mbt
    from pc_host.reference_map import DEFAULT_REFERENCE_MAP as DEFAULT

    fresh = reference_map_from_mbt(rpm=(1500.0, 4000.0), map_kpa=(55.0,))
    for rpm, ppp in zip((1500.0, 4000.0), fresh.ppp_deg[0], strict=True):
        assert DEFAULT.lookup(rpm, 55.0) == pytest.approx(ppp, abs=0.01)


def test_mapped_is_scheduled_at_the_anchor_and_follows_the_map_elsewhere():
    m, s = get_controller("mapped"), get_controller("scheduled")
    rng = np.random.default_rng(1)
    for n in range(30):
        u = ControlInput(1, n, 16.0 + rng.normal(0, 2), True, 16.0, 0.0, 1500.0, 55.0)
        assert m.update(u) == s.update(u)
    # speed 4500 rpm: the reference moves ~3.1 deg earlier, fed forward as more advance
    from pc_host.reference_map import DEFAULT_REFERENCE_MAP as DEFAULT

    shift = DEFAULT.shift(4500.0, 55.0)
    assert -3.5 < shift < -2.5
    before = m.state(1).ref
    cmd = m.update(ControlInput(1, 30, 16.0, True, 16.0, 0.0, 4500.0, 55.0))
    assert m.state(1).ref == pytest.approx(before + shift, abs=0.2)
    assert cmd > -shift / 0.8 - 0.5
    # no operating point given: the commanded reference as is
    assert get_controller("mapped").update(ci(16.0, 0.0)) == pytest.approx(0.0)
