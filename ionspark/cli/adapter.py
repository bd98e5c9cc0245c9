"""``ionspark slcan-pty``: an emulated slcan (CANable-style) adapter on a pty, bridged to
a bus, for trying a node on python-can's ``slcan`` interface without the hardware."""

from __future__ import annotations

import argparse
import sys

from ionspark.cli.args import positive_int


def add_subparser(sub) -> None:
    p = sub.add_parser("slcan-pty", help="an emulated slcan serial CAN adapter on a pty, "
                                         "bridged to a bus (try --interface slcan without one)")
    g = p.add_argument_group("the CAN side")
    g.add_argument("--interface", required=True,
                   help="python-can interface the adapter is wired to, e.g. udp_multicast, "
                        "socketcan (the bus the other nodes use)")
    g.add_argument("--channel", help="its channel (vcan0, a multicast group, ...)")
    g.add_argument("--classic", action="store_true",
                   help="a classic CAN adapter (CANable 1.0 slcan firmware): no d/D/b/B "
                        "frames, FD frames from the bus dropped")
    p.add_argument("--baud", type=positive_int,
                   help="serial line rate in bit/s (8N1: baud/10 bytes/s each way); default "
                        "unlimited, as a USB CDC adapter")
    p.add_argument("--buffer-frames", type=positive_int, default=None, metavar="N",
                   help="received frames the adapter holds for the line before it drops them "
                        "(default 256)")
    p.add_argument("--link", metavar="PATH",
                   help="also make PATH a symlink to the pty (a fixed name for --channel)")
    p.add_argument("--json", action="store_true", help="print the adapter's counts at the end")
    p.set_defaults(handler=_do_slcan_pty)


def _do_slcan_pty(args: argparse.Namespace):
    import signal
    import threading

    from ionspark.lab.buses import bus_config, describe_bus, open_bus
    from ionspark.lab.options import RunOptions
    from ionspark.lab.slcan_pty import BUFFER_FRAMES, SlcanPty

    opts = RunOptions(interface=args.interface, channel=args.channel, classic=args.classic)
    bus = open_bus(opts)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    try:
        pty = SlcanPty(bus, fd=not args.classic, baud=args.baud, link=args.link,
                       buffer_frames=args.buffer_frames or BUFFER_FRAMES).start()
        where = f"{pty.path}" + (f" (link {args.link})" if args.link else "")
        print(f"ionspark slcan-pty: adapter on {where}, bridged to "
              f"{describe_bus(bus_config(opts))}; python-can: --interface slcan "
              f"--channel {pty.path}"
              + ("" if args.baud is None else f", line {args.baud} baud"), file=sys.stderr,
              flush=True)
        while not stop.wait(0.2) and pty.error is None:
            pass
        counts = pty.close()
        if pty.error is not None:
            raise OSError(f"the emulated adapter stopped: {pty.error!r}")
    finally:
        bus.shutdown()
    if not args.json:
        print(f"ionspark slcan-pty: {counts['to_bus']} frames to the bus, {counts['to_host']}"
              f" to the host, {counts['overrun_drops']} dropped (adapter queue full)",
              file=sys.stderr)
    return counts
