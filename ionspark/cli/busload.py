"""``ionspark busload``: the CAN bus load of the per-cycle schedule, from the DBC."""

from __future__ import annotations

import argparse

from ionspark.cli.args import UsageError, positive_float, positive_int


def add_subparser(sub) -> None:
    p = sub.add_parser("busload", help="CAN bus load of the per-cycle schedule, from the DBC")
    p.add_argument("--rpm", type=positive_float, help="engine speed (default: a table)")
    p.add_argument("--cylinders", type=int, choices=range(1, 9), metavar="1-8",
                   help="cylinders (default: a table)")
    p.add_argument("--pressure-cylinders", type=int, metavar="N",
                   help="of them, how many publish the pressure buffer (default: all)")
    p.add_argument("--classic", action="store_true", help="classic CAN (default: CAN FD)")
    p.add_argument("--bitrate", type=positive_int, help="nominal bit rate, bit/s (500000)")
    p.add_argument("--data-bitrate", type=positive_int,
                   help="CAN FD data-phase bit rate, bit/s (2000000)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=_do_busload)


def _do_busload(args: argparse.Namespace):
    from dbc import bus_load, busload_report

    kwargs = {"classic": args.classic, "bitrate": args.bitrate or 500_000,
              "data_bitrate": args.data_bitrate or 2_000_000}
    one_bus = args.classic or args.bitrate or args.data_bitrate
    plain = args.pressure_cylinders is None
    if args.rpm is None and args.cylinders is None and not args.json and not one_bus and plain:
        print(busload_report())  # the README's table: FD and classic, 1, 4, 6 and 8 cylinders
        return None
    if args.classic and args.data_bitrate:
        raise UsageError("--data-bitrate is for CAN FD; a classic bus has one bit rate")
    label = ("classic " if args.classic else "FD ") + f"{kwargs['bitrate'] / 1e3:g}k" + (
        "" if args.classic else f"/{kwargs['data_bitrate'] / 1e6:g}M")
    bus = [(label, args.classic, kwargs["bitrate"], kwargs["data_bitrate"])]
    cylinders = (1, 4, 6, 8) if args.cylinders is None else (args.cylinders,)
    pressure = args.pressure_cylinders
    if pressure is not None and not 0 <= pressure <= min(cylinders):
        raise UsageError(f"--pressure-cylinders must be within 0..{min(cylinders)} "
                         f"(the cylinders), not {pressure}")
    if not args.json:  # the table's speeds and cylinders where not given
        rpms = (1000, 3000, 6000) if args.rpm is None else (args.rpm,)
        print(busload_report(rpms, cylinders, bus, pressure_cylinders=pressure))
        return None
    return bus_load(6000.0 if args.rpm is None else args.rpm,
                    4 if args.cylinders is None else args.cylinders, **kwargs,
                    pressure_cylinders=pressure)

