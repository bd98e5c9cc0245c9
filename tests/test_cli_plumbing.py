"""The command line's plumbing: node commands and JSON output.

Nodes run as processes get every setting of the run (ionspark.lab.spawn.node_argv).

A run option that node_argv does not pass on is silently replaced by its
default in the node processes (socketcan, udp_multicast, ...): the adaptive
host used the package's thermal-trim calibration whatever --trim-calibration
said. Every experiment option of `ionspark run` must reach each node command
and parse back to the same value there.
"""

from __future__ import annotations

import ionspark.cli
import ionspark.lab.spawn

RUN = ["run", "--scenario", "controller-on", "--pace", "lockstep", "--cylinders", "6",
       "--firing-order", "1-5-3-6-2-4", "--pressure-cylinders", "1", "--cycles", "12",
       "--rpm", "3000", "--controller", "adaptive", "--gain", "0.2",
       "--trim-calibration", "/tmp/my-trim.json", "--seed", "9", "--interface", "socketcan",
       "--channel", "vcan0", "--bitrate", "500000", "--data-bitrate", "2000000", "--classic",
       "--log", "run.blf", "--log", "run.mf4", "--log-channel", "can1"]
SETTINGS = ("scenario", "pace", "cylinders", "firing_order", "pressure_cylinders", "cycles",
            "rpm", "controller", "gain", "trim_calibration", "seed", "interface", "channel",
            "bitrate", "data_bitrate", "classic")


def test_every_run_setting_reaches_every_node_command(tmp_path):
    parser = ionspark.cli.build_parser()
    run_args = parser.parse_args(RUN)
    for role in ionspark.lab.spawn.COMMANDS:
        argv = ionspark.lab.spawn.node_argv(role, run_args, tmp_path / role)
        assert argv[1:3] == ["-m", "ionspark"]
        node_args = parser.parse_args(argv[3:])
        for name in SETTINGS:
            assert getattr(node_args, name) == getattr(run_args, name), (role, name)
        if role == "recorder":  # the logs are the recorder's alone
            assert node_args.log == run_args.log == ["run.blf", "run.mf4"]
            assert node_args.log_channel == run_args.log_channel == "can1"


def test_json_output_takes_numpy_arrays_and_scalars():
    """ionspark.jsonable.jsonable: what --json prints (arrays raised on .item())."""
    import json

    import numpy as np

    obj = {"a": np.array([1.0, np.nan, 3.0]), "b": np.float32(2.5), "c": (np.int64(4),),
           "d": np.array([[1, 2], [3, 4]]), "e": float("inf"), "f": "text"}
    assert json.loads(json.dumps(ionspark.jsonable.jsonable(obj), allow_nan=False)) == {
        "a": [1.0, None, 3.0], "b": 2.5, "c": [4], "d": [[1, 2], [3, 4]], "e": None,
        "f": "text"}
