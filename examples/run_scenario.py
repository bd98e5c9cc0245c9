"""Run a shipped scenario through the Python API and plot its closed loop.

    python examples/run_scenario.py --out out/example --cycles 150

The PPP reference of "square-wave" steps 14 <-> 20 deg ATDC every 60 cycles; the host
estimates the PPP from the ion current and moves the spark to follow it.
"""

import argparse

import matplotlib

matplotlib.use("Agg")  # write files only: no display needed (a server, CI)
import matplotlib.pyplot as plt  # noqa: E402 - after the backend is chosen

import ionspark  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description="Run a scenario and plot PPP and spark advance.")
    p.add_argument("--scenario", default="square-wave",
                   help=f"one of {', '.join(ionspark.scenario_names())}, or a .toml file")
    p.add_argument("--cycles", type=int, default=150, help="engine cycles (default 150)")
    p.add_argument("--out", default="out/example", help="output directory")
    args = p.parse_args()

    # plots=False: the run's own figure (experiment.png) is skipped; we draw ours below.
    # A loop that did not close would be reported as a LoopWarning on stderr.
    result = ionspark.run_experiment(args.scenario, cycles=args.cycles, out=args.out,
                                     plots=False)
    s = result.summary
    print(f"cycles: {s['cycles']} cylinder-cycles in {s['wall_s']:.1f} s, "
          f"deadline misses {s['deadline_misses']}")
    for cylinder, h in s["loop_health"].items():
        verdict = "closed" if h["closed_loop_effective"] else f"not closed ({h['reason']})"
        print(f"loop health: {cylinder}: {verdict}")
    print(f"host latency: p50 {s['host_latency_ms_p50']:.2f} ms, "
          f"p99 {s['host_latency_ms_p99']:.2f} ms")

    c = result.cycles  # the columns of cycles.csv; empty cells (no estimate) are NaN
    one = c["cylinder"] == 1  # the first cylinder's rows (a scenario may have several)
    cycle = c["cycle"][one]
    fig, (ppp, spark) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    ppp.plot(cycle, c["ppp_true_deg"][one], lw=0.8, label="true (plant)")
    ppp.plot(cycle, c["ppp_est_deg"][one], ".", ms=4, label="estimate (ion current)")
    ppp.step(cycle, c["ppp_ref_deg"][one], where="post", color="k", label="reference")
    ppp.set_ylabel("PPP, deg ATDC")
    ppp.legend(loc="upper right", fontsize="small")
    spark.plot(cycle, c["spark_advance_deg"][one], color="tab:red")
    spark.set_ylabel("spark advance, deg BTDC")
    spark.set_xlabel("cycle")
    fig.suptitle(f"{s['scenario']}: cylinder 1")
    path = result.out_dir / "ppp_and_spark.png"
    fig.savefig(path, dpi=100)
    print(f"figure: {path}")


if __name__ == "__main__":
    main()
