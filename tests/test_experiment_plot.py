"""The experiment figure: every cylinder of the table, unusable stretches shaded,
misfires marked instead of drawn as motored torque."""

import matplotlib.pyplot as plt
import numpy as np
import pytest

from ionspark.results.plots import experiment_figure, plot_experiment, unusable_stretches

HELD = "no usable estimate: correction held"
FED = "no usable ion estimate: pressure fed back"


def table(cylinders, n=120, loop_state=True):
    """Cycle-table columns of ``cylinders``; cylinder 2 (if any) holds from 60 to 90,
    cylinder 3 falls back to pressure from 80; cycle 40 of every cylinder misfires."""
    rows = {k: [] for k in ("cycle", "cylinder", "ppp_ref_deg", "ppp_true_deg", "ppp_est_deg",
                            "misfire", "spark_advance_deg", "torque_nm", "controller_on",
                            "water_on", "estimate_status", "loop_state")}
    rng = np.random.default_rng(0)
    k = np.arange(n)
    for cyl in cylinders:
        status = np.array(["ok"] * n, object)
        state = np.where(k < 20, "open", "closed").astype(object)
        if cyl == 2:
            status[50:90] = "no_post_flame"
            state[60:90] = "holding"
        if cyl == 3:
            state[80:] = "pressure_fallback"
        misfire = (k == 40).astype(float)
        rows["cycle"] += list(k)
        rows["cylinder"] += [cyl] * n
        rows["ppp_ref_deg"] += [16.0] * n
        rows["ppp_true_deg"] += list(16 + rng.normal(0, 3, n))
        rows["ppp_est_deg"] += list(np.where(status == "ok", 16 + rng.normal(0, 3, n), np.nan))
        rows["misfire"] += list(misfire)
        rows["spark_advance_deg"] += list(20 + 0.01 * k)
        rows["torque_nm"] += list(np.where(misfire == 1, -50.0, 47 + rng.normal(0, 1, n)))
        rows["controller_on"] += list((k >= 20).astype(float))
        rows["water_on"] += [0.0] * n
        rows["estimate_status"] += list(status)
        rows["loop_state"] += list(state)
    if not loop_state:
        del rows["loop_state"]
    return {key: np.array(v, dtype=object if key in ("estimate_status", "loop_state")
                          else float) for key, v in rows.items()}


def panels(fig):
    """The PPP panels (titled by cylinder) and the figure's legend labels."""
    ppp = [ax for ax in fig.axes if ax.get_title().startswith("cylinder")]
    legend = next(ax.get_legend() for ax in fig.axes if ax.get_legend() is not None)
    return ppp, [t.get_text() for t in legend.get_texts()]


@pytest.mark.parametrize("cylinders", [(1,), (1, 2, 3, 4), (1, 2, 3, 4, 5, 6, 7, 8), (2, 7)])
def test_one_panel_column_per_cylinder_present(cylinders):
    fig = experiment_figure(table(cylinders), "t")
    ppp, labels = panels(fig)
    assert [ax.get_title() for ax in ppp] == [f"cylinder {k}" for k in cylinders]
    assert len(fig.axes) == 3 * len(cylinders) + 1  # PPP, spark, torque each; the legend
    assert len(labels) == len(set(labels))  # every entry once
    assert (HELD in labels) == (2 in cylinders) and (FED in labels) == (3 in cylinders)
    plt.close(fig)


def test_misfires_are_marked_not_drawn_as_motored_torque():
    fig = experiment_figure(table((1,)))
    torque_ax = fig.axes[2]
    drawn = np.concatenate([np.asarray(line.get_ydata(), float) for line in torque_ax.lines
                            if not line.get_label().startswith("misfire")])
    assert np.nanmin(drawn) > 40  # the -50 Nm of the misfired cycle is nowhere
    ticks = [line for line in torque_ax.lines if line.get_label().startswith("misfire")]
    assert len(ticks) == 1 and list(ticks[0].get_xdata()) == [40.0]
    assert torque_ax.get_ylim()[0] > 0
    plt.close(fig)


def test_the_ion_estimate_is_not_drawn_where_the_pressure_was_fed_back():
    fig = experiment_figure(table((3,)))
    est = next(line for line in fig.axes[0].lines if "ion" in line.get_label())
    y = np.asarray(est.get_ydata(), float)
    assert np.isfinite(y[20:80]).all() and np.isnan(y[80:]).all()
    plt.close(fig)


def test_stretches_from_the_loop_state_or_from_the_estimates():
    c = table((2,))
    held = unusable_stretches(c)["holding"]
    assert np.flatnonzero(held).tolist() == list(range(60, 90))
    del c["loop_state"]  # an older table: 10 unusable in a row while the controller is on
    held = unusable_stretches(c)["holding"]
    assert np.flatnonzero(held).tolist() == list(range(59, 90))
    assert not unusable_stretches(c)["pressure_fallback"].any()


def test_the_png_is_written_and_an_absent_cylinder_is_a_clear_error(tmp_path):
    import csv

    c = table((1, 2), loop_state=False)
    path = tmp_path / "cycles.csv"
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(c))
        w.writerows(zip(*[["" if isinstance(v, float) and np.isnan(v) else v for v in col]
                          for col in c.values()], strict=True))
    out = plot_experiment(path, tmp_path, title="two cylinders")
    assert out == tmp_path / "experiment.png" and out.stat().st_size > 10_000
    with pytest.raises(ValueError, match="no rows of cylinder"):
        experiment_figure(c, cylinders=[5])
