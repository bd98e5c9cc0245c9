"""Figure of ``ionspark study efficiency``: where each disturbance puts the
optimum, where the loop held the PPP, and what it cost (Publ. 7 Sec. 6.5,
Fig. 30 read per disturbance)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def row_label(r: dict) -> str:
    return f"w{r['water']:g} b{r['burn_scale']:g}\nC1 {r['c1_scale']:g}"


def plot_efficiency(res: dict, out_dir) -> Path:
    """``efficiency_<controller>.png`` in ``out_dir``: per grid row, the MBT PPP
    against the loop's mean PPP, and the loss against MBT of the closed and
    the open loop. The loss axis is logarithmic: a loss below 0.001 % (or
    negative, when the loop beat the fixed MBT spark on those draws) is drawn
    at 0.001 %."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ionspark.results.figure_io import save_figure

    rows = res["rows"]
    x = np.arange(len(rows))
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(11, 6.5), sharex=True)
    a1.plot(x, [r["mbt_ppp_deg"] for r in rows], "ks", ms=6, label="PPP at MBT (optimum)")
    a1.plot(x, [r["closed_loop_ppp_mean_deg"] for r in rows], "o", color="tab:red", ms=5,
            label=f"closed loop ({res['controller']}): mean PPP held")
    a1.axhline(res["ppp_ref_deg"], color="0.5", ls="--", lw=1,
               label=f"commanded reference {res['ppp_ref_deg']:.2f}°")
    a1.set_ylabel("PPP [° ATDC]")
    top = max(max(r["mbt_ppp_deg"], r["closed_loop_ppp_mean_deg"]) for r in rows)
    a1.set_ylim(top=top + 2.5)  # room for the legend above the points
    a1.legend(fontsize=8, loc="upper center", ncol=3)
    a1.set_title(f"{res['controller']}, {res['rpm']:g} rpm, {res['map_kpa']:g} kPa: "
                 f"mean loss against MBT closed {res['closed_loop_loss_pct']:.3f} %, "
                 f"open {res['open_loop_loss_pct']:.3f} %", fontsize=10)
    w = 0.38
    a2.bar(x - w / 2, [max(r["open_loop_loss_pct"], 1e-3) for r in rows], w, color="0.7",
           label="open loop (base map)")
    a2.bar(x + w / 2, [max(r["closed_loop_loss_pct"], 1e-3) for r in rows], w,
           color="tab:red", label="closed loop",
           yerr=[r["closed_loop_loss_se_pct"] for r in rows], error_kw={"lw": 0.8})
    a2.axhline(0.3, color="k", lw=0.8, ls=":", label="0.3 %")
    a2.set_yscale("log")
    a2.set_ylim(top=40.0)
    a2.set_ylabel("work lost against MBT [%]")
    a2.legend(fontsize=8, loc="upper center", ncol=3)
    a2.set_xticks(x)
    a2.set_xticklabels([row_label(r) for r in rows], fontsize=7)
    a2.set_xlabel("disturbance: water level, burn-angle scale, heat-transfer C1 scale")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return save_figure(fig, out / f"efficiency_{res['controller']}.png")
