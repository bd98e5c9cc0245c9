"""The goals of the closed loop at every operating point (what ``ionspark study range`` checks).

Over the last 100 cycles with the controller on, per cylinder:

* ``ok_share`` >= 85 %: the host's estimate is usable in that share of cycles;
* ``false_misfire_share`` <= 1 %: the host says misfire while the plant fired;
* ``|ppp_error_deg|`` <= 0.5 deg: mean true (pressure) PPP minus the reference,
  the thesis's "PPP held at the reference" (Publ. 5 Sec. 6.4);
* ``sa_sd_deg`` <= 1 deg: the spark moves no more than ~1 deg from cyclic
  variation (Publ. 3 Sec. 5).
"""

from __future__ import annotations

import math

OK_SHARE_MIN = 0.85
FALSE_MISFIRE_SHARE_MAX = 0.01
PPP_ERROR_ABS_MAX_DEG = 0.5
SA_SD_MAX_DEG = 1.0
GOAL_NAMES = ("ok_share", "false_misfire_share", "ppp_error_deg", "sa_sd_deg")
#: the goal of each metric, as text (tables, plots, docs)
GOAL_TEXT = {"ok_share": ">= 85 %", "false_misfire_share": "<= 1 %",
             "ppp_error_deg": "|e| <= 0.5 deg", "sa_sd_deg": "<= 1 deg"}


def meets_goals(metrics: dict) -> dict[str, bool]:
    """Per goal, whether ``metrics`` meets it; a missing or NaN figure does not."""

    def finite(key: str) -> float | None:
        v = metrics.get(key)
        return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None

    ok, fm = finite("ok_share"), finite("false_misfire_share")
    err, sd = finite("ppp_error_deg"), finite("sa_sd_deg")
    return {
        "ok_share": ok is not None and ok >= OK_SHARE_MIN,
        "false_misfire_share": fm is not None and fm <= FALSE_MISFIRE_SHARE_MAX,
        "ppp_error_deg": err is not None and abs(err) <= PPP_ERROR_ABS_MAX_DEG,
        "sa_sd_deg": sd is not None and sd <= SA_SD_MAX_DEG,
    }
