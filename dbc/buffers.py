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

from dataclasses import dataclass, field

import can
import numpy as np
from cantools.database.can import Message

from .contract import BufferSpec, Contract, load_contract
from .fastpath import FrameDecodeError
from .faults import FaultCounters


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
    kind: str, cylinder: int, cycle: int, counts: np.ndarray, classic: bool = False
) -> list[can.Message]:
    """The frames carrying one combustion's ``counts`` (uint, one per sample, 0..4095).

    ``cycle`` may be any non-negative int: frames carry it modulo their cycle
    field (16 bits FD, 8 bits classic). Raises ``ValueError`` on bad counts.
    """
    spec = load_contract(classic).buffer(kind)
    return frames_from_payloads(spec, spec.codec.pack(cylinder, cycle, counts))


def frames_from_payloads(spec: BufferSpec, payloads: np.ndarray) -> list[can.Message]:
    frame_id, extended, fd, brs = _frame_header(spec.message)
    data, n = payloads.tobytes(), payloads.shape[1]  # one copy out of numpy, then slices
    return [
        can.Message(
            arbitration_id=frame_id,
            is_extended_id=extended,
            is_fd=fd,
            bitrate_switch=brs,
            data=data[k : k + n],
        )
        for k in range(0, len(data), n)
    ]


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


@dataclass
class _Partial:
    name: str
    cycle_raw: int
    payloads: dict[int, bytes]
    missing: set[int]
    poisoned: bool = False


class BufferAssembler:
    """Collects segment frames per (kind, cylinder, cycle); yields complete buffers.

    ``feed(msg)`` returns a :class:`Buffer` when the last missing segment of a
    combustion arrives, else None. Faults (counted in ``faults``, frames and
    buffers dropped, nothing raised):

    * ``bad_length`` / ``out_of_range`` (segment not in the DBC): the frame;
    * ``duplicate_segment``: a segment seen twice for one cycle (also after the
      buffer completed): the whole buffer is dropped, once;
    * ``incomplete_buffer``: a frame of a newer cycle arrives, or :meth:`flush`
      is called, while the old one still misses segments.

    ``classic``: the variant to accept (False = CAN FD, True = classic, None =
    both). Classic frames carry only the low byte of the cycle; pass
    ``cycle_hint`` (the cycle you expect, e.g. from EngineState) to ``feed`` to
    get the full number back, otherwise it is extended from the previous buffer
    of that cylinder (FD cycles likewise past 65535).
    """

    def __init__(self, faults: FaultCounters | None = None, classic: bool | None = False) -> None:
        self.faults = faults if faults is not None else FaultCounters()
        self.contract: Contract = load_contract(classic)
        self.completed = 0
        self._partial: dict[tuple[str, int], _Partial] = {}
        self._done: dict[tuple[str, int], list[int | bool]] = {}  # [cycle_raw, dup counted]
        self._last_cycle: dict[tuple[str, int], int] = {}  # last full cycle yielded

    def accepts(self, msg: can.Message) -> bool:
        """True if ``msg`` is a buffer frame of this assembler's variant."""
        return self.contract.buffer_for_id(msg.arbitration_id) is not None

    @property
    def pending(self) -> int:
        """Buffers started and not yet complete."""
        return sum(1 for p in self._partial.values() if not p.poisoned)

    def feed(self, msg: can.Message, cycle_hint: int | None = None) -> Buffer | None:
        spec = self.contract.buffer_for_id(msg.arbitration_id)
        if spec is None or msg.is_error_frame or msg.is_remote_frame:
            return None
        try:
            data = bytes(msg.data)
            seg, cylinder, cycle_raw = spec.codec.header(data)
        except FrameDecodeError as exc:
            self.faults.count(exc.reason, spec.name)
            return None
        key = (spec.name, cylinder)
        done = self._done.get(key)
        if done is not None and done[0] == cycle_raw:
            if not done[1]:
                self.faults.count("duplicate_segment", spec.name)
                done[1] = True
            return None
        part = self._partial.get(key)
        if part is not None and part.cycle_raw != cycle_raw:
            if not part.poisoned:
                self.faults.count("incomplete_buffer", spec.name)
            part = None
        if part is None:
            part = _Partial(spec.name, cycle_raw, {}, set(spec.codec.segments))
            self._partial[key] = part
        if part.poisoned:
            return None
        if seg not in part.missing:
            self.faults.count("duplicate_segment", spec.name)
            part.poisoned = True
            return None
        part.missing.discard(seg)
        part.payloads[seg] = data
        if part.missing:
            return None
        del self._partial[key]
        self._done[key] = [cycle_raw, False]
        self.completed += 1
        return Buffer(
            spec.kind,
            cylinder,
            self._full_cycle(key, spec, cycle_raw, cycle_hint),
            spec.codec.unpack_buffer(part.payloads),
            spec.angles(),
        )

    def flush(self) -> None:
        """Count every unfinished buffer as ``incomplete_buffer`` and forget it."""
        for part in self._partial.values():
            if not part.poisoned:
                self.faults.count("incomplete_buffer", part.name)
        self._partial.clear()

    def _full_cycle(
        self, key: tuple[str, int], spec: BufferSpec, raw: int, hint: int | None
    ) -> int:
        bits = spec.cycle_signal.length
        ref = hint if hint is not None else self._last_cycle.get(key)
        full = raw if ref is None else extend_cycle(raw, ref, bits)
        self._last_cycle[key] = full
        return full
