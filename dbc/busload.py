"""Bus load of the ionspark schedule, from the DBC's frames.

Schedule: per combustion of each cylinder (rpm/120 combustions/s per
cylinder for a 4-stroke engine) every message with ``SendTrigger =
Combustion`` is sent once, multiplexed buffers once per segment (the
pressure buffer and its check frame only for the cylinders with the
validation pressure sensor); messages with a ``GenMsgCycleTime`` are sent at
that period.

Frame lengths, 11-bit identifiers, worst-case bit stuffing:

* Classic CAN (Tindell, Burns & Wellings 1995; as corrected in Davis, Burns,
  Bril & Lukkien, "Controller Area Network (CAN) schedulability analysis:
  Refuted, revisited and revised", Real-Time Systems 35(3), 2007, eq. 3):
  ``47 + 8n + floor((34 + 8n - 1) / 4)`` bits, the 47 including the 3-bit
  interframe space, the 34 + 8n bits SOF..CRC being subject to stuffing
  (one stuff bit after the first 5 equal bits, then one per 4).
* CAN FD (frame format of ISO 11898-1:2015, sec. 10.4; the same worst-case
  stuffing bound applied to the region the standard stuffs dynamically,
  SOF..end of data field):
  arbitration phase at the nominal rate: SOF, 11-bit ID, RRS, IDE, FDF, res,
  BRS = 17 bits, plus the 3 dynamic stuff bits that can fall before BRS ends;
  data phase at the data rate (with BRS): ESI + DLC = 5 bits, 8n data bits,
  the remaining ``floor((17 + 5 + 8n - 1) / 4) - 3`` dynamic stuff bits, the
  4-bit stuff count, CRC-17 (n <= 16) or CRC-21 (n > 16) and its fixed stuff
  bits (one before the stuff count and one after every 4 bits: 6 or 7);
  back at the nominal rate: CRC delimiter, ACK, ACK delimiter, 7-bit EOF,
  3-bit interframe space = 13 bits (the CRC delimiter, where the rate
  switches back, counted whole at the nominal rate: conservative).
"""

from __future__ import annotations

from collections.abc import Sequence

from cantools.database.can import Message

from .contract import Contract, load_contract

_CLASSIC_FIXED = 47  # SOF..EOF + IFS, 11-bit ID, without data and stuff bits
_CLASSIC_STUFFED = 34  # SOF, ID, RTR, IDE, r0, DLC, CRC: the bits subject to stuffing
_FD_ARBITRATION = 17  # SOF, ID(11), RRS, IDE, FDF, res, BRS
_FD_ARBITRATION_STUFF = 3  # worst-case stuff bits inserted before BRS has been sent
_FD_CONTROL = 5  # ESI + DLC
_FD_STUFF_COUNT = 4  # 3-bit Gray-coded count + parity
_FD_TAIL = 13  # CRC delimiter, ACK, ACK delimiter, EOF(7), IFS(3)


def classic_frame_bits(n: int, worst_case: bool = True) -> int:
    """Bits of a classic CAN data frame with ``n`` data bytes (11-bit ID), IFS included."""
    stuff = (_CLASSIC_STUFFED + 8 * n - 1) // 4 if worst_case else 0
    return _CLASSIC_FIXED + 8 * n + stuff


def fd_frame_bits(n: int, worst_case: bool = True) -> tuple[int, int]:
    """``(nominal-phase bits, data-phase bits)`` of a CAN FD frame with ``n`` data bytes."""
    crc, fixed_stuff = (17, 6) if n <= 16 else (21, 7)
    dynamic = (_FD_ARBITRATION + _FD_CONTROL + 8 * n - 1) // 4 if worst_case else 0
    nominal_stuff = min(dynamic, _FD_ARBITRATION_STUFF)
    nominal = _FD_ARBITRATION + nominal_stuff + _FD_TAIL
    data = _FD_CONTROL + 8 * n + (dynamic - nominal_stuff) + _FD_STUFF_COUNT + crc + fixed_stuff
    return nominal, data


def frame_time(
    message: Message,
    contract: Contract,
    bitrate: float,
    data_bitrate: float,
    worst_case: bool = True,
) -> tuple[int, int, float]:
    """``(nominal bits, data-phase bits, seconds)`` of one frame of ``message``."""
    brs = message.is_fd and str(contract.attribute(message, "CANFD_BRS")) == "1"
    return frame_seconds(message.length, message.is_fd, brs, bitrate, data_bitrate, worst_case)


def frame_seconds(
    n: int,
    fd: bool,
    brs: bool,
    bitrate: float,
    data_bitrate: float,
    worst_case: bool = True,
) -> tuple[int, int, float]:
    """``(nominal bits, data-phase bits, seconds)`` of one frame of ``n`` data bytes,
    CAN FD or classic, the data phase at ``data_bitrate`` when ``brs`` (a frame seen
    on a bus: ``ionspark monitor`` measures the load with it)."""
    if not fd:
        bits = classic_frame_bits(n, worst_case)
        return bits, 0, bits / bitrate
    nominal, data = fd_frame_bits(n, worst_case)
    return nominal, data, nominal / bitrate + data / (data_bitrate if brs else bitrate)


def _frames_per_combustion(message: Message, contract: Contract) -> int:
    spec = contract.buffer_for_id(message.frame_id)
    return spec.n_segments if spec is not None else 1


def _pressure_only(message: Message) -> bool:
    """Sent only for the cylinders with a pressure sensor (the buffer, its check)."""
    return message.name.startswith("PressureBuffer")


def bus_load(
    rpm: float,
    cylinders: int,
    classic: bool = False,
    bitrate: float = 500_000,
    data_bitrate: float = 2_000_000,
    *,
    worst_case: bool = True,
    pressure_cylinders: int | None = None,
) -> dict:
    """Bus load of the full schedule at ``rpm`` with ``cylinders`` monitored cylinders,
    ``pressure_cylinders`` of them (default: all) publishing the pressure buffer.

    Returns a dict: ``load`` (fraction of bus time, > 1 means the schedule does
    not fit), ``frames_per_s``, ``bits_per_s`` (``nominal``, ``data``),
    ``combustions_per_s``, ``rpm_at_full_load`` (where ``load`` reaches 1) and
    ``messages``: per message ``frames_per_s``, ``bits_nominal``,
    ``bits_data`` (per frame), ``frame_time_s`` and ``load``.
    """
    contract = load_contract(classic)
    sensed = cylinders if pressure_cylinders is None else pressure_cylinders
    if not 0 <= sensed <= cylinders:
        raise ValueError(f"pressure_cylinders must be within 0..{cylinders}, not {sensed}")
    combustions = rpm / 120.0 * cylinders
    per_message: dict[str, dict[str, float]] = {}
    fixed_load = 0.0  # cyclic part
    per_rpm = 0.0  # bus time per second per rpm of the per-combustion part
    for m in contract.db.messages:
        trigger = contract.attribute(m, "SendTrigger")
        period_ms = m.cycle_time or 0
        nominal, data, t = frame_time(m, contract, bitrate, data_bitrate, worst_case)
        if trigger == "Combustion":
            n = _frames_per_combustion(m, contract)
            senders = sensed if _pressure_only(m) else cylinders
            fps = rpm / 120.0 * senders * n
            per_rpm += n * t * senders / 120.0
        elif period_ms > 0:
            fps = 1000.0 / period_ms
            fixed_load += fps * t
        else:
            continue
        per_message[m.name] = {
            "frames_per_s": fps,
            "bits_nominal": nominal,
            "bits_data": data,
            "frame_time_s": t,
            "load": fps * t,
        }
    load = sum(v["load"] for v in per_message.values())
    return {
        "rpm": rpm,
        "cylinders": cylinders,
        "pressure_cylinders": sensed,
        "classic": classic,
        "bitrate": bitrate,
        "data_bitrate": None if classic else data_bitrate,
        "worst_case_stuffing": worst_case,
        "combustions_per_s": combustions,
        "frames_per_s": sum(v["frames_per_s"] for v in per_message.values()),
        "bits_per_s": {
            "nominal": sum(v["frames_per_s"] * v["bits_nominal"] for v in per_message.values()),
            "data": sum(v["frames_per_s"] * v["bits_data"] for v in per_message.values()),
        },
        "load": load,
        "rpm_at_full_load": (1.0 - fixed_load) / per_rpm if per_rpm > 0 else float("inf"),
        "messages": per_message,
    }


#: (label, classic, bitrate, data_bitrate) of the buses the report compares.
DEFAULT_BUSES: tuple[tuple[str, bool, int, int], ...] = (
    ("FD 500k/2M", False, 500_000, 2_000_000),
    ("classic 500k", True, 500_000, 500_000),
    ("classic 1M", True, 1_000_000, 1_000_000),
)


def busload_report(
    rpms: Sequence[float] = (1000, 3000, 6000),
    cylinders: Sequence[int] = (1, 4, 6, 8),
    buses: Sequence[tuple[str, bool, int, int]] = DEFAULT_BUSES,
    *,
    worst_case: bool = True,
    detail: bool = False,
    pressure_cylinders: int | None = None,
) -> str:
    """Plain-text table of :func:`bus_load` over buses x cylinders x rpm
    (``pressure_cylinders``: how many publish the pressure buffer, default all).

    ``detail`` appends the per-message breakdown of each bus at the highest
    rpm and cylinder count.
    """
    head = (
        f"{'bus':<13} {'cyl':>3} {'rpm':>6} {'comb/s':>7} {'frames/s':>9} "
        f"{'kbit/s nom':>10} {'kbit/s data':>11} {'load %':>7} {'rpm@100%':>9}"
    )
    lines = [head, "-" * len(head)]
    for label, classic, br, dbr in buses:
        for cyl in cylinders:
            for rpm in rpms:
                r = bus_load(rpm, cyl, classic, br, dbr, worst_case=worst_case,
                             pressure_cylinders=pressure_cylinders)
                lines.append(
                    f"{label:<13} {cyl:>3} {rpm:>6.0f} {r['combustions_per_s']:>7.1f} "
                    f"{r['frames_per_s']:>9.0f} {r['bits_per_s']['nominal'] / 1e3:>10.1f} "
                    f"{r['bits_per_s']['data'] / 1e3:>11.1f} {100 * r['load']:>7.1f} "
                    f"{r['rpm_at_full_load']:>9.0f}"
                )
    stuffing = "worst-case" if worst_case else "no"
    lines.append(f"({stuffing} bit stuffing; load > 100 % means the schedule does not fit)")
    if detail:
        for label, classic, br, dbr in buses:
            r = bus_load(max(rpms), max(cylinders), classic, br, dbr, worst_case=worst_case,
                         pressure_cylinders=pressure_cylinders)
            lines += ["", f"{label}, {max(cylinders)} cyl, {max(rpms):.0f} rpm:"]
            lines.append(
                f"  {'message':<22} {'frames/s':>9} {'bits':>9} {'us/frame':>9} {'load %':>7}"
            )
            for name, v in r["messages"].items():
                bits = (
                    f"{v['bits_nominal']}+{v['bits_data']}" if v["bits_data"] else v["bits_nominal"]
                )
                lines.append(
                    f"  {name:<22} {v['frames_per_s']:>9.1f} {bits!s:>9} "
                    f"{1e6 * v['frame_time_s']:>9.1f} {100 * v['load']:>7.2f}"
                )
    return "\n".join(lines)
