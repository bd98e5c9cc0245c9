"""Cost of one cycle's ion current, on the DAQ grid and on the solver's fine grid.

    python bench/ion_speed.py
"""

from __future__ import annotations

import timeit

import numpy as np

from plant.daq import DAQ_THETA_DEG, sample
from plant.ion import draw_ion_shape, ion_current_ua
from plant.params import SAAB_23, HeatReleaseParams
from plant.pressure import simulate_pressure_cycle


def main(n: int = 2000) -> None:
    rpm, ig, dtd = 2300.0, -22.0, 23.0
    tr = simulate_pressure_cycle(SAAB_23, HeatReleaseParams(), rpm, ig, dtd, 17.0)
    shape = draw_ion_shape(np.random.default_rng(0))
    daq = [sample(tr.theta_deg, y) for y in (tr.pressure_pa, tr.temperature_k, tr.gamma)]
    grids = {
        f"DAQ grid ({len(DAQ_THETA_DEG)} samples)": (DAQ_THETA_DEG, *daq),
        f"fine grid ({len(tr.theta_deg)} points)": (tr.theta_deg, tr.pressure_pa,
                                                   tr.temperature_k, tr.gamma),
    }
    rng = np.random.default_rng(1)
    t_draw = min(timeit.repeat(lambda: draw_ion_shape(rng), number=n, repeat=5)) / n
    print(f"draw_ion_shape: {t_draw * 1e6:6.1f} us per cycle")
    for name, (th, p, t, g) in grids.items():
        def run(th=th, p=p, t=t, g=g):
            ion_current_ua(th, p, t, g, ig, rpm, dtd, shape)
        best = min(timeit.repeat(run, number=n, repeat=5)) / n
        print(f"ion_current_ua on the {name}: {best * 1e6:6.1f} us per cycle")


if __name__ == "__main__":
    main()
