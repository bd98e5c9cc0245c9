"""Ion and pressure buffers: split one combustion's samples into frames and put them back.

>>> frames = segment_buffer("ion", cylinder=1, cycle=7, counts=np.zeros(128, np.uint16))
>>> asm = BufferAssembler()
>>> done = [b for f in frames if (b := asm.feed(f)) is not None]
>>> done[0].cycle, done[0].counts.shape
(7, (128,))

Scaling (raw ADC count <-> µA / bar), the number of samples, the segment
layout and the sample angles all come from the DBC through :mod:`dbc.contract`.
"""

from __future__ import annotations

import functools
import itertools
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import can
import numpy as np
from cantools.database.can import Message

from .contract import (
    BUFFER_CRC,
    COUNTER,
    CYLINDER,
    BufferCheckSpec,
    BufferSpec,
    Contract,
    load_contract,
)
from .fastpath import FrameDecodeError
from .faults import FaultCounters

if TYPE_CHECKING:
    from .plausibility import CycleWindow


def counts_to_physical(kind: str, counts: np.ndarray) -> np.ndarray:
    """Raw ADC counts -> µA (ion) or bar (pressure), with the DBC's factor and offset."""
    factor, offset, _ = load_contract(None).scaling(kind)
    return np.asarray(counts, dtype=np.float64) * factor + offset


def physical_to_counts(kind: str, values: np.ndarray) -> np.ndarray:
    """µA / bar -> raw ADC counts (rounded, clipped to the ADC range), uint16."""
    factor, offset, max_count = load_contract(None).scaling(kind)
    raw = np.rint((np.asarray(values, dtype=np.float64) - offset) / factor)
    return np.clip(np.nan_to_num(raw, nan=0.0), 0, max_count).astype(np.uint16)


#: Cycles of slack for the test cell's cycle fields, which the bus carries modulo their
#: width like every cycle. A ``FromCycle`` (16 bits) is at most the test cell's lead (2
#: cycles) ahead of the engine and, as the test cell dates a repeat of its present state
#: no earlier than the latest engine cycle it has seen, only a test cell's lag behind it.
#: A ``NextStepCycle`` (32 bits, as a step may be scheduled any distance ahead) is at most
#: a test cell's lag behind. Reading each within a window that reaches this far in the
#: unexpected direction keeps them right over any run length.
COMMAND_CYCLE_SLACK = 1024


def extend_cycle(raw: int, reference: int, bits: int, ahead: int | None = None) -> int:
    """The cycle number congruent to ``raw`` modulo ``2**bits`` in the window of
    ``2**bits`` cycles that ends ``ahead`` cycles after ``reference`` (default: the
    one closest to ``reference``)."""
    modulo = 1 << bits
    if ahead is None:
        ahead = modulo // 2 - 1
    delta = (raw - reference) % modulo
    if delta > ahead:
        delta -= modulo
    return reference + delta


def extend_from_cycle(raw: int, reference: int, bits: int) -> int:
    """A command's FromCycle near the receiver's latest engine cycle ``reference``:
    up to :data:`COMMAND_CYCLE_SLACK` ahead of it, else in the past."""
    return extend_cycle(raw, reference, bits, ahead=COMMAND_CYCLE_SLACK)


def extend_next_cycle(raw: int, reference: int, bits: int) -> int:
    """An announced next step (``NextStepCycle``): up to :data:`COMMAND_CYCLE_SLACK`
    behind ``reference``, else ahead of it."""
    return extend_cycle(raw, reference, bits, ahead=(1 << bits) - 1 - COMMAND_CYCLE_SLACK)


def segment_buffer(
    kind: str, cylinder: int, cycle: int, counts: np.ndarray, classic: bool = False,
    counter: int = 0,
) -> list[can.Message]:
    """The frames carrying one combustion's ``counts`` (uint, one per sample, 0..4095).

    ``cycle`` may be any non-negative int: frames carry it modulo their cycle
    field (16 bits FD, 8 bits classic). ``counter`` is the buffer's E2E alive
    counter (the sender's count of buffers of this kind and cylinder; taken
    modulo 16). With CAN FD the counter and the buffer's CRC-32 go into every
    segment; a classic buffer ends with its check frame. Raises ``ValueError``
    on bad counts.
    """
    spec = load_contract(classic).buffer(kind)
    return frames_from_payloads(spec, spec.codec.pack(cylinder, cycle, counts), cylinder,
                                cycle, counter)


def buffer_crc(check: BufferCheckSpec, payloads: bytes | bytearray) -> int:
    """CRC-32 (IEEE 802.3, zlib's) over the Data ID (2 bytes, little-endian) and
    ``payloads``: every segment in order, the in-segment check fields zero."""
    return zlib.crc32(payloads, zlib.crc32(check.data_id.to_bytes(2, "little")))


def _check_bytes(check: BufferCheckSpec) -> tuple[int, int]:
    """(counter byte, first CRC byte) of an in-segment check (low nibble, 4 bytes)."""
    return check.counter.start // 8, check.crc.start // 8


def frames_from_payloads(spec: BufferSpec, payloads: np.ndarray, cylinder: int, cycle: int,
                         counter: int = 0) -> list[can.Message]:
    """The frames of one buffer from its packed segments (``codec.pack``), with its
    E2E check filled in: in the segments (FD) or as a check frame after them."""
    frame_id, extended, fd, brs = _frame_header(spec.message)
    check = spec.check
    counter %= check.counter_modulo
    if check.message is None:
        cbyte, crc0 = _check_bytes(check)
        crc = buffer_crc(check, payloads.tobytes())
        payloads[:, cbyte] |= counter
        payloads[:, crc0:crc0 + 4] = np.frombuffer(crc.to_bytes(4, "little"), np.uint8)
    data, n = payloads.tobytes(), payloads.shape[1]  # one copy out of numpy, then slices
    frames = [
        can.Message(
            arbitration_id=frame_id,
            is_extended_id=extended,
            is_fd=fd,
            bitrate_switch=brs,
            data=data[k : k + n],
        )
        for k in range(0, len(data), n)
    ]
    if check.message is not None:
        frames.append(_check_encoder().encode(check.message.name, {
            COUNTER: counter, CYLINDER: cylinder, "Cycle": cycle,
            BUFFER_CRC: buffer_crc(check, data)}))
    return frames


_FRAME_HEADERS: dict[int, tuple[Message, tuple[int, bool, bool, bool]]] = {}


def _frame_header(m: Message) -> tuple[int, bool, bool, bool]:
    """(frame id, extended, FD, bit-rate switch) of a buffer message: read from the
    DBC once per message, not once per combustion (the attribute lookup was a
    third of the frame building)."""
    hit = _FRAME_HEADERS.get(id(m))
    if hit is None or hit[0] is not m:
        brs = m.is_fd and str(load_contract(None).attribute(m, "CANFD_BRS")) == "1"
        hit = (m, (m.frame_id, m.is_extended_frame, m.is_fd, brs))
        _FRAME_HEADERS[id(m)] = hit  # the message is kept: its id stays unique
    return hit[1]


@functools.cache
def _check_encoder():
    from .e2e import Encoder  # e2e imports this module (extend_cycle)

    return Encoder(classic=True)


@dataclass(frozen=True)
class Buffer:
    """One complete combustion buffer."""

    kind: str
    cylinder: int
    cycle: int
    counts: np.ndarray  # uint16 (n_samples,)
    angles: np.ndarray = field(repr=False)  # deg ATDC of each sample

    def physical(self) -> np.ndarray:
        """Samples in µA (ion) or bar (pressure)."""
        return counts_to_physical(self.kind, self.counts)


#: Different payloads kept for one segment slot of one buffer: the real one and a
#: stray or forged one that arrived first. The buffer's CRC tells them apart.
CANDIDATES_PER_SEGMENT = 2
#: Buffers of one kind and cylinder open at once (for different cycles): a real one, a
#: late one, strays. Opening one more gives up the oldest (``incomplete_buffer``).
OPEN_BUFFERS = 3


@dataclass
class _Partial:
    spec: BufferSpec
    cycle_raw: int
    slots: dict[int, list[bytes]]  # segment -> its different payloads, first come first
    checks: list[tuple[int, int, int]] = field(default_factory=list)  # (counter, cycle, crc)
    failed: bool = False  # counted as bad_buffer_crc already (not again as incomplete)

    @property
    def filled(self) -> bool:
        return len(self.slots) == len(self.spec.codec.segments)


class BufferAssembler:
    """Collects segment frames per (kind, cylinder, cycle); yields complete, checked buffers.

    ``feed(msg)`` returns a :class:`Buffer` when a combustion's segments are all
    in and reproduce the buffer's CRC-32 (with a classic bus, once its check
    frame has come too), else None. A buffer is E2E protected as a whole (see
    :class:`dbc.contract.BufferCheckSpec`): its alive counter must advance like
    a control frame's, and its CRC-32 covers every segment, headers included.

    Faults (counted in ``faults``, frames and buffers dropped, nothing raised):

    * ``bad_length`` / ``out_of_range`` (segment not in the DBC): the frame;
    * ``implausible`` (``window``: a cylinder the run does not have, a cycle
      outside the window around the engine's present cycle): the frame;
    * ``duplicate_segment``: a segment seen again for one cycle (also after the
      buffer completed). The same bytes change nothing; different bytes are kept
      beside the first (up to :data:`CANDIDATES_PER_SEGMENT`), and the CRC
      decides which belong to the buffer, so a stray segment never spoils it;
    * ``bad_buffer_crc``: no combination of the segments kept reproduces the CRC
      (counted once; the buffer waits for the real segment until a newer buffer
      completes); ``bad_crc`` / ``stale_counter`` / ``repeated_counter``:
      a check frame's own E2E, or the buffer's counter;
    * ``incomplete_buffer``: the buffer of a newer cycle completes, more than
      :data:`OPEN_BUFFERS` are open, or :meth:`flush` is called, while an older one
      still misses segments (or its check). A stray frame for another cycle opens a
      buffer of its own, so it never spoils the one being assembled.

    ``classic``: the variant to accept (False = CAN FD, True = classic, None =
    both). Classic frames carry only the low byte of the cycle; pass
    ``cycle_hint`` (the cycle you expect, e.g. from EngineState) to ``feed`` to
    get the full number back, otherwise it is extended from the window's
    present cycle or the previous buffer of that cylinder (FD cycles likewise
    past 65535).
    """

    def __init__(self, faults: FaultCounters | None = None, classic: bool | None = False,
                 window: CycleWindow | None = None) -> None:
        self.faults = faults if faults is not None else FaultCounters()
        self.contract: Contract = load_contract(classic)
        self.window = window
        self.completed = 0
        # (message, cylinder) -> cycle_raw -> the buffer being assembled: a stray frame
        # for another cycle opens one of its own instead of spoiling the real one
        self._partial: dict[tuple[str, int], dict[int, _Partial]] = {}
        # (message, cylinder) -> cycle_raw -> duplicate counted, for the latest buffers done
        self._done: dict[tuple[str, int], dict[int, bool]] = {}
        self._last_cycle: dict[tuple[str, int], int] = {}  # last full cycle yielded
        self._counters: dict[tuple[str, int], list] = {}  # alive-counter streams of buffers
        self._check_rx = None

    def accepts(self, msg: can.Message) -> bool:
        """True if ``msg`` is a buffer frame (or a buffer's check frame) of this variant."""
        return not msg.is_extended_id and (
            self.contract.buffer_for_id(msg.arbitration_id) is not None
            or self.contract.buffer_check_for_id(msg.arbitration_id) is not None)

    @property
    def pending(self) -> int:
        """Buffers started and not yet complete."""
        return sum(len(parts) for parts in self._partial.values())

    def feed(self, msg: can.Message, cycle_hint: int | None = None) -> Buffer | None:
        if msg.is_error_frame or msg.is_remote_frame or not self.accepts(msg):
            return None
        spec = self.contract.buffer_for_id(msg.arbitration_id)
        if spec is None:
            checked = self.contract.buffer_check_for_id(msg.arbitration_id)
            return None if checked is None else self._feed_check(checked, msg, cycle_hint)
        try:
            data = bytes(msg.data)
            seg, cylinder, cycle_raw = spec.codec.header(data)
        except FrameDecodeError as exc:
            self.faults.count(exc.reason, spec.name)
            return None
        if not self._plausible(cylinder, cycle_raw, spec.cycle_signal.length):
            self.faults.count("implausible", spec.name)
            return None
        part = self._part(spec, cylinder, cycle_raw)
        if part is None:
            return None
        slot = part.slots.setdefault(seg, [])
        if slot:
            self.faults.count("duplicate_segment", spec.name)
            if data in slot or len(slot) >= CANDIDATES_PER_SEGMENT:
                return None
        slot.append(data)
        return self._complete(spec, cylinder, part, cycle_hint)

    def _feed_check(self, spec: BufferSpec, msg: can.Message,
                    cycle_hint: int | None) -> Buffer | None:
        check = spec.check
        rx = self._checker().check(msg)
        if rx is None or not rx.ok:  # counted by the checker (same fault counters)
            return None
        s = rx.signals
        cylinder, cycle = int(s[CYLINDER]), int(s["Cycle"])
        bits = spec.cycle_signal.length
        if not self._plausible(cylinder, cycle, check.message.get_signal_by_name("Cycle").length):
            self.faults.count("implausible", check.message.name)
            return None
        part = self._part(spec, cylinder, cycle % (1 << bits))
        if part is None:
            return None
        entry = (int(s[COUNTER]), cycle, int(s[BUFFER_CRC]))
        if entry not in part.checks and len(part.checks) < CANDIDATES_PER_SEGMENT:
            part.checks.append(entry)
        return self._complete(spec, cylinder, part, cycle_hint)

    def _checker(self):
        if self._check_rx is None:
            from .e2e import Checker  # e2e imports this module (extend_cycle)

            self._check_rx = Checker(None, classic=self.contract.classic, faults=self.faults)
        return self._check_rx

    def _plausible(self, cylinder: int, raw: int, bits: int) -> bool:
        return self.window is None or self.window.frame_ok(cylinder, raw, bits)

    def _part(self, spec: BufferSpec, cylinder: int, cycle_raw: int) -> _Partial | None:
        """The buffer being assembled for this frame's combustion (None: it is done)."""
        key = (spec.name, cylinder)
        done = self._done.get(key, {})
        if cycle_raw in done:
            if not done[cycle_raw]:
                self.faults.count("duplicate_segment", spec.name)
                done[cycle_raw] = True
            return None
        parts = self._partial.setdefault(key, {})
        part = parts.get(cycle_raw)
        if part is None:
            if len(parts) >= OPEN_BUFFERS:  # the oldest opened will not complete now
                self._drop(parts, next(iter(parts)))
            part = parts[cycle_raw] = _Partial(spec, cycle_raw, {})
        return part

    def _drop(self, parts: dict[int, _Partial], cycle_raw: int) -> None:
        part = parts.pop(cycle_raw)
        if not part.failed:
            self.faults.count("incomplete_buffer", part.spec.name)

    def _complete(self, spec: BufferSpec, cylinder: int, part: _Partial,
                  cycle_hint: int | None) -> Buffer | None:
        check = spec.check
        if not part.filled or (check.message is not None and not part.checks):
            return None
        found = self._verified(spec, part)
        if found is None:
            # A stray frame took a slot (or was the check) before the real one came: the
            # buffer stays open for it, and is given up when a newer one completes.
            if not part.failed:
                self.faults.count("bad_buffer_crc", spec.name)
                part.failed = True
            return None
        payloads, counter, full_cycle = found
        self._finish(spec, cylinder, part)
        reason = self._counter_step(spec, cylinder, counter)
        if reason is not None:
            self.faults.count(reason, spec.name)
            return None
        self.completed += 1
        if full_cycle is not None and cycle_hint is None:
            cycle_hint = full_cycle
        return Buffer(
            spec.kind,
            cylinder,
            self._full_cycle((spec.name, cylinder), spec, part.cycle_raw, cycle_hint),
            spec.codec.unpack_buffer(payloads),
            spec.angles(),
        )

    def _finish(self, spec: BufferSpec, cylinder: int, part: _Partial) -> None:
        """``part`` is done (delivered or dropped): the buffers of earlier cycles still
        open will not complete now (a newer combustion's buffer is in)."""
        key = (spec.name, cylinder)
        parts = self._partial[key]
        del parts[part.cycle_raw]
        modulo = spec.codec.cycle_modulo
        for raw in [r for r in parts if 0 < (part.cycle_raw - r) % modulo < modulo // 2]:
            self._drop(parts, raw)
        done = self._done.setdefault(key, {})
        done[part.cycle_raw] = False
        while len(done) > OPEN_BUFFERS:
            del done[next(iter(done))]

    def _verified(self, spec: BufferSpec,
                  part: _Partial) -> tuple[list[bytes], int, int | None] | None:
        """The segments that reproduce the buffer's CRC, its counter and (classic)
        full cycle; None if no combination of the kept payloads does."""
        check = spec.check
        slots = [part.slots[seg] for seg in spec.codec.segments]
        for payloads in itertools.product(*slots):  # almost always exactly one
            if check.message is None:
                counter = _in_segment_check(check, payloads)
                if counter is not None:
                    return list(payloads), counter, None
                continue
            crc = buffer_crc(check, b"".join(payloads))
            for counter, cycle, claimed in part.checks:
                if claimed == crc:
                    return list(payloads), counter, cycle
        return None

    def _counter_step(self, spec: BufferSpec, cylinder: int, counter: int) -> str | None:
        from .e2e import alive_counter_step

        check = spec.check
        return alive_counter_step(self._counters, (spec.name, cylinder), counter,
                                  check.counter_modulo, check.max_delta)

    def flush(self) -> None:
        """Count every unfinished buffer as ``incomplete_buffer`` and forget it."""
        for parts in self._partial.values():
            for raw in list(parts):
                self._drop(parts, raw)

    def _full_cycle(
        self, key: tuple[str, int], spec: BufferSpec, raw: int, hint: int | None
    ) -> int:
        bits = spec.cycle_signal.length
        ref = hint
        if ref is None and self.window is not None:
            ref = self.window.present(key[1])
        if ref is None:
            ref = self._last_cycle.get(key)
        full = raw if ref is None else extend_cycle(raw, ref, bits)
        self._last_cycle[key] = full
        return full


def _in_segment_check(check: BufferCheckSpec, payloads: tuple[bytes, ...]) -> int | None:
    """The alive counter of a buffer whose segments all carry the same counter and
    CRC-32 and reproduce that CRC; None if they do not."""
    cbyte, crc0 = _check_bytes(check)
    first = payloads[0]
    counter, claimed = first[cbyte] & 0x0F, first[crc0:crc0 + 4]
    joined = bytearray()
    for p in payloads:
        if p[cbyte] & 0x0F != counter or p[crc0:crc0 + 4] != claimed:
            return None
        joined += p
    n = len(first)
    for k in range(0, len(joined), n):
        joined[k + cbyte] &= 0xF0
        joined[k + crc0:k + crc0 + 4] = bytes(4)
    return counter if buffer_crc(check, joined) == int.from_bytes(claimed, "little") else None
