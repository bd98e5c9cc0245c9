"""The host's loop state machine and what a run says about its loop."""

import pytest

from ionspark.results.loop_report import fell_back, not_closed, overall_effective, warnings
from pc_host.loop_state import LoopStates


def feed(loops, usable, applied=True, cylinder=1, pressure_selected=False):
    return [loops.update(cylinder, u, applied, pressure_selected) for u in usable]


def test_holding_after_k_unusable_estimates_in_a_row_and_closed_again_on_the_first_usable():
    loops = LoopStates("hold", after=3)
    states = feed(loops, [True, False, False, False, False, True, False])
    assert states == ["closed", "closed", "closed", "holding", "holding", "closed", "closed"]
    assert not loops.on_pressure(1)
    assert loops.summary()["cycles"] == {"cylinder_1": {"closed": 5, "holding": 2}}


def test_open_while_the_ecu_applies_no_correction_and_the_selected_pressure_mode():
    loops = LoopStates("hold", after=2)
    assert feed(loops, [False, False, False], applied=False) == ["open"] * 3
    # the run of unusable estimates went on while open: on switch-on it is holding
    assert feed(loops, [False]) == ["holding"]
    assert feed(loops, [False], pressure_selected=True) == ["pressure"]


def test_fallback_to_pressure_from_the_cycle_after_k_unusable_and_back_after_k_usable():
    loops = LoopStates("pressure", after=3)
    states = feed(loops, [False, False, False])
    assert states == ["closed", "closed", "holding"]  # those cycles were fed by the ion current
    assert loops.on_pressure(1)
    states = feed(loops, [False, True, True, True, True])
    assert states == ["pressure_fallback"] * 4 + ["closed"]  # 3 usable in a row: ion again
    assert not loops.on_pressure(1)


def test_cylinders_are_independent():
    loops = LoopStates("pressure", after=2)
    feed(loops, [False, False], cylinder=3)
    feed(loops, [True, True], cylinder=1)
    assert loops.on_pressure(3) and not loops.on_pressure(1)
    assert list(loops.summary()["cycles"]) == ["cylinder_1", "cylinder_3"]


@pytest.mark.parametrize("fallback, after", [("map", 10), ("hold", 0)])
def test_bad_settings_are_refused(fallback, after):
    with pytest.raises(ValueError, match="fallback"):
        LoopStates(fallback, after)


def test_host_config_refuses_a_bad_fallback_in_one_line():
    from pc_host.node import HostConfig

    with pytest.raises(ValueError, match=r"^host: fallback must be one of hold, pressure"):
        HostConfig(fallback="ecu").validate()


def health(ok_share, on=100, window=100, states=None, **counts):
    return {"controller_on_cycles": on, "window_cycles": window, "ok_share": ok_share,
            "closed_loop_effective": on > 0 and ok_share is not None and ok_share >= 0.5,
            "status_counts": counts or {"ok": round(100 * (ok_share or 0))},
            "loop_state_counts": states}


def test_overall_effective():
    assert overall_effective({"cylinder_1": health(None, on=0, window=0)}) is None
    assert overall_effective({"cylinder_1": health(0.9), "cylinder_2": health(0.8)}) is True
    assert overall_effective({"cylinder_1": health(0.9), "cylinder_2": health(0.1)}) is False
    # a cylinder whose controller never came on while another's did
    assert overall_effective({"cylinder_1": health(0.9),
                              "cylinder_2": health(None, on=0, window=0)}) is False


def test_the_not_closed_line_names_the_cylinders_their_shares_the_causes_and_the_state():
    h = {"cylinder_1": health(0.02, ok=2, no_post_flame=81, misfire=17,
                              states={"holding": 80, "closed": 20}),
         "cylinder_2": health(0.9),
         "cylinder_3": health(0.04, ok=4, no_post_flame=60, misfire=36,
                              states={"holding": 90})}
    assert not_closed(h) == ("the loop did not close on cylinders 1, 3: 2 % and 4 % of the "
                             "last 100 estimates usable (no_post_flame, misfire); "
                             "holding the map correction")
    assert not_closed({"cylinder_2": health(0.9)}) is None
    assert not_closed({"cylinder_1": health(None, on=0, window=0)}) is None  # nothing to say
    # an older table without the state column: no state named
    assert not_closed({"cylinder_4": health(0.1, ok=10, poor_fit=90)}) == (
        "the loop did not close on cylinder 4: 10 % of the last 100 estimates usable (poor_fit)")


def test_the_fallback_line():
    h = {"cylinder_1": health(1.0, states={"pressure_fallback": 95, "closed": 5}),
         "cylinder_2": health(1.0, states={"closed": 100})}
    assert fell_back(h) == ("ion estimates unusable on cylinder 1: fell back to pressure "
                            "feedback in 95 % of the last 100 cycles")
    assert warnings(h) == [fell_back(h)]
    assert warnings({"cylinder_2": health(1.0, states={"closed": 100})}) == []


def test_no_fallback_where_no_pressure_comes():
    loops = LoopStates("pressure", after=2)
    states = [loops.update(1, False, True, pressure_available=False) for _ in range(4)]
    assert states == ["closed", "holding", "holding", "holding"] and not loops.on_pressure(1)
    loops.update(1, False, True)  # its pressure arrives: from the next cycle on
    assert loops.on_pressure(1)
    loops.update(1, False, True, pressure_available=False)  # and stops: back to holding
    assert not loops.on_pressure(1)
