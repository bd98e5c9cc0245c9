"""Typical ion-current buffers at 1500 and 6000 rpm, and at 6000 rpm with the burn
model's speed hump extrapolated (docs/high-speed.md):
``python docs/make_ion_buffers_figure.py``.

Rows: 1500 rpm; 6000 rpm with the burn model's speed hump extrapolated past
the thesis's 3500 rpm (the variant high-speed.md compares with); 6000 rpm.
Each at 55 kPa and that engine's MBT spark, four consecutive cycles with
cycle-to-cycle variation, through the DAQ and the DBC's ADC as the host
receives them (with the ion-sense offset). Shaded: the ignition window the
host zeroes (Publ. 2 eq. 1 plus its 1-deg margin); dashed: the model's
flame front and post flame; green: true PPP; magenta: the host's estimate.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from pc_host.estimators import get_estimator  # noqa: E402
from pc_host.window import DEFAULT_EXTRA_DEG, ignition_window_end_deg  # noqa: E402
from plant.daq import DAQ_THETA_DEG  # noqa: E402
from plant.engine import EngineConfig, mbt, run_cycle  # noqa: E402
from plant.ion import draw_ion_shape, ion_components_ua  # noqa: E402
from plant.ion_sense import IonOffsetDrift, IonSenseParams  # noqa: E402
from plant.measurement import adc_scales_from_dbc, measure_cycle  # noqa: E402

OUT = Path(__file__).parent / "figures" / "ion_buffers_1500_6000.png"
CYCLES = 4


def engines():
    saab = EngineConfig.from_preset("saab")
    old = replace(saab, burn=replace(saab.burn, speed_data_max_rpm=1e9))  # the hump extrapolated
    return [("1500 rpm", saab, 1500.0), ("6000 rpm, hump extrapolated", old,
                                          6000.0), ("6000 rpm", saab, 6000.0)]


def main(out: Path = OUT) -> Path:
    scales = adc_scales_from_dbc()
    rows = engines()
    fig, axes = plt.subplots(len(rows), CYCLES, figsize=(15, 3.1 * len(rows)), sharex=True)
    for ax_row, (label, engine, rpm) in zip(axes, rows, strict=True):
        cfg = engine.with_operating_point(rpm, 55.0)
        sa = mbt(cfg.deterministic()).spark_advance_deg
        rng, shape_rng = np.random.default_rng(11), np.random.default_rng(11)
        offset = IonOffsetDrift(IonSenseParams(), np.random.default_rng(12))
        est = get_estimator("kullback")
        window_end = ignition_window_end_deg(sa, rpm) + DEFAULT_EXTRA_DEG
        for k, ax in enumerate(ax_row):
            cycle = run_cycle(cfg, sa, rng)
            state = rng.bit_generator.state
            ch = measure_cycle(cycle, rng, scales, ion_offset_ua=offset.advance(120.0 / rpm))
            shape_rng.bit_generator.state = state  # the same shape draws, noise-free parts
            tr = cycle.trace
            parts = ion_components_ua(tr.theta_deg, tr.pressure_pa, tr.temperature_k, tr.gamma,
                                      tr.ignition_deg, rpm, cycle.result.dtd_deg,
                                      replace(draw_ion_shape(shape_rng), noise=None))
            e = est.estimate(DAQ_THETA_DEG, ch.ion_adc_ua, sa, rpm)
            ax.axvspan(-sa, window_end, color="0.88", label="ignition window (zeroed)")
            ax.plot(DAQ_THETA_DEG, ch.ion_adc_ua, "k", lw=1.0, label="ion current (DAQ)")
            ax.plot(tr.theta_deg, parts.flame_front, "b--", lw=0.8, label="flame front")
            ax.plot(tr.theta_deg, parts.post_flame, "r--", lw=0.8, label="post flame")
            ax.axvline(cycle.result.ppp_deg, color="g", lw=1.2, label="true PPP")
            if np.isfinite(e.ppp_deg):
                ax.axvline(e.ppp_deg, color="m", ls=":", lw=1.5, label="estimate")
            ax.set_xlim(-35, 95)
            ax.set_title(f"{label}, SA {sa:.1f} deg: {e.status}", fontsize=8)
            if k == 0:
                ax.set_ylabel("uA")
        for ax in ax_row:
            ax.set_ylim(-6, max(a.get_ylim()[1] for a in ax_row))
    axes[0][0].legend(fontsize=6, loc="upper right")
    for ax in axes[-1]:
        ax.set_xlabel("crank angle (deg ATDC)")
    fig.suptitle("Typical ion-current buffers at 55 kPa and MBT spark, as the host receives them; "
                 "middle row: the burn model's speed hump extrapolated past 3500 rpm", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    return out


if __name__ == "__main__":
    print(main(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT))
