"""Step-response figures on a made-up record whose answer is known."""

import numpy as np

from ionspark.results.analysis import segment_zero_phase, step_metrics, zero_phase_lp


def test_first_order_step_settles_when_the_lp_filtered_ppp_enters_the_band():
    n = 200
    cycle = np.arange(n)
    ref = np.where(cycle < 100, 14.0, 20.0)
    # a plant that follows the reference with a 10-cycle time constant, no noise
    true = np.empty(n)
    y = 14.0
    for k in range(n):
        y += (ref[k] - y) / 10.0
        true[k] = y
    spark = 20.0 + 0.01 * cycle
    steps = step_metrics(cycle, ref, true, spark, np.ones(n))
    assert [s["from_cycle"] for s in steps] == [0, 100]
    second = steps[1]
    assert 15 <= second["settle_cycles"] <= 40  # ~ (10 + 10 LP) * ln(6/1)
    # the causal filter adds its own lag on top
    assert second["settle_cycles_causal_lp"] > second["settle_cycles"] + 4
    assert abs(second["ppp_error_deg"]) < 1.0
    assert second["sa_std_deg"] < 0.3


def test_steps_with_the_controller_off_are_not_scored_and_never_settling_is_none():
    n = 100
    ref = np.where(np.arange(n) < 50, 14.0, 20.0)
    steps = step_metrics(np.arange(n), ref, np.full(n, 14.0), np.zeros(n),
                         np.r_[np.zeros(50), np.ones(50)])
    assert len(steps) == 1 and steps[0]["from_cycle"] == 50
    assert steps[0]["settle_cycles"] is None


def test_zero_phase_settle_of_an_instant_step_is_the_filters_own_spread():
    """A noise-free jump of 6 deg: the forward-backward filter's residual k
    cycles after the step is 6 * 0.9**(k+1) / 1.9, within 1 deg from k = 10;
    the causal filter's is 6 * 0.9**(k+1), within 1 deg from k = 17."""
    n = 200
    ref = np.where(np.arange(n) < 100, 14.0, 20.0)
    steps = step_metrics(np.arange(n), ref, ref.copy(), np.zeros(n), np.ones(n))
    assert steps[1]["settle_cycles"] == 10
    assert steps[1]["settle_cycles_causal_lp"] == 17
    # a jump 5 cycles late settles 5 cycles later: the filter does not lead
    late = np.where(np.arange(n) < 105, 14.0, 20.0)
    steps = step_metrics(np.arange(n), ref, late, np.zeros(n), np.ones(n))
    assert steps[1]["settle_cycles"] == 15


def test_a_step_does_not_leak_into_the_segment_before_it():
    n = 120
    ref = np.where(np.arange(n) < 60, 14.0, 20.0)
    zp = segment_zero_phase(ref.copy(), [0, 60])
    assert np.allclose(zp[:60], 14.0)  # the whole-record filter would rise before 60
    whole = zero_phase_lp(ref)
    assert whole[59] > 16.0


def test_zero_phase_filter_has_unit_gain_bridges_misfires_and_keeps_edges_quiet():
    rng = np.random.default_rng(1)
    x = 16.0 + rng.normal(0.0, 2.6, (400, 60))
    y = np.array([zero_phase_lp(row) for row in x])
    assert abs(np.mean(y) - 16.0) < 0.05
    # Gustafsson's edges: the last sample's spread is that of the causal filter
    # (2.6 * sqrt(0.1 / 1.9) = 0.60 deg), not of one raw sample
    assert np.std(y[:, -1]) < 0.8 and np.std(y[:, 0]) < 0.8
    gap = np.r_[np.full(20, 10.0), np.nan, np.full(20, 10.0)]
    out = zero_phase_lp(gap)
    assert np.isnan(out[20]) and np.allclose(out[np.isfinite(out)], 10.0)


def test_settle_and_error_are_against_the_reference_the_loop_held():
    """An adaptive loop holds commanded + trim: a PPP sitting on that is settled
    with no error, and the steps are still those of the commanded reference;
    cycles without a report fall back to the commanded reference."""
    n = 200
    ref = np.where(np.arange(n) < 100, 14.0, 20.0)
    used = ref + 1.5  # a trim of 1.5 deg
    used[:5] = np.nan
    steps = step_metrics(np.arange(n), ref, ref + 1.5, np.zeros(n), np.ones(n),
                         ppp_ref_used=used)
    assert [s["from_cycle"] for s in steps] == [0, 100]
    assert steps[1]["settle_cycles"] == 10
    assert abs(steps[1]["ppp_error_deg"]) < 1e-9
    against_commanded = step_metrics(np.arange(n), ref, ref + 1.5, np.zeros(n), np.ones(n))
    assert against_commanded[1]["ppp_error_deg"] > 1.4
