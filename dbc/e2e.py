"""End-to-end protection at the edge of each node: one encoder, one checker.

Control frames (those with ``Crc`` and ``AliveCounter`` signals in the DBC)
follow the AUTOSAR E2E profile 1 layout: CRC8 SAE J1850 (poly 0x1D, init
0xFF, xor-out 0xFF) in byte 0, computed over the message's 16-bit Data ID
(low byte, then high byte; DBC attribute ``E2EDataID``) followed by every
data byte except the CRC byte; a 4-bit alive counter in the low nibble of
byte 1, one sequence per (message, cylinder), 0..15 wrapping.

Sender::

    enc = Encoder()
    bus.send(enc.encode("HostCorrection", {"Cylinder": 1, "Cycle": k, "Correction": 0.4,
                                           "PppEstimate": 16.2, "EstimateStatus": "ok"}))

Receiver (one Checker per node; it also decodes the unprotected messages)::

    rx = Checker("ECU", faults=faults, window=CycleWindow(cylinders=(1, 3)))
    r = rx.check(msg, expect_cycle=k - 1)
    if r is not None and r.ok: use(r.name, r.signals)

``check`` returns None for frames the node does not subscribe to (the DBC's
receivers) and for error/remote frames, else an :class:`Rx` whose ``reason``
is None or one of :data:`dbc.faults.FRAME_REASONS`. It never raises.

The order of the checks is what keeps a bad frame from changing anything:
length, CRC, decode, then plausibility (the ``window``: a configured cylinder,
a cycle near the engine's), then the caller's expected cycle, and only then the
alive counter, so a frame rejected for any reason leaves the counter state as
it was. The counter of a stream that jumps (a sender that restarted, or a
forged frame whose CRC matched) is not believed at once: the jump is rejected
and remembered, and the stream is trusted again only when the next frame
advances consistently from it (AUTOSAR's E2E state machine in miniature). The
first frame of a cyclic message's stream (test-cell commands, heartbeats) is
not acted upon either (reason ``unconfirmed``, counted apart, not a fault): it
comes again within its period. A per-combustion frame's first is accepted when
it is plausible.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import can
import numpy as np
from cantools.database.can import Message
from cantools.database.namedsignalvalue import NamedSignalValue

from .contract import (
    COMMAND_CYCLE_SIGNALS,
    COUNTER,
    CRC,
    CYCLE_SIGNALS,
    CYLINDER,
    ENGINE_STATE,
    E2ESpec,
    load_contract,
)
from .faults import FaultCounters
from .plausibility import CycleWindow
from .scalar_codec import ScalarCodec

SignalValue = float | int | str
CyclePredicate = Callable[[str, int | None, int], bool]


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE_SAE_J1850 = _crc8_table(0x1D)


def crc8_sae_j1850(data: bytes | bytearray, init: int = 0xFF, xor_out: int = 0xFF) -> int:
    """CRC-8 SAE J1850 (AUTOSAR ``Crc_CalculateCRC8``): poly 0x1D, init 0xFF, xor-out 0xFF."""
    crc = init
    for b in data:
        crc = _TABLE_SAE_J1850[crc ^ b]
    return crc ^ xor_out


def e2e_crc(spec: E2ESpec, data: bytes | bytearray) -> int:
    """The E2E CRC of a payload: CRC-8 SAE J1850 over Data ID low, Data ID high,
    then all bytes but the CRC byte. The Data ID's two bytes are folded into the
    register once per ID (cached), and the payload is run around the CRC byte
    without building the input: every control frame of every node goes through it."""
    crc = _data_id_state(spec.data_id)
    table, skip = _TABLE_SAE_J1850, spec.crc_byte
    for i, b in enumerate(data):
        if i != skip:
            crc = table[crc ^ b]
    return crc ^ 0xFF


@functools.cache
def _data_id_state(data_id: int) -> int:
    crc = 0xFF
    for b in (data_id & 0xFF, data_id >> 8):
        crc = _TABLE_SAE_J1850[crc ^ b]
    return crc


@dataclass(frozen=True)
class _Layout:
    """What encoding and checking one message needs, read from the DBC once.

    The encoder checks ranges itself (the DBC's physical minimum/maximum, the
    choice names) and packs with :class:`ScalarCodec`, without cantools'
    much slower per-call checks and codec walk; there are several control
    frames per cylinder-cycle in every node.
    """

    message: Message
    spec: E2ESpec | None
    defaults: dict[str, SignalValue]
    required: frozenset[str]
    limits: dict[str, tuple[float, float]]  # physical range of numeric signals
    # the signals whose raw field can hold more than the DBC's [minimum|maximum]
    checked_limits: tuple[tuple[str, tuple[float, float]], ...]
    choices: dict[str, dict[int, str]]  # raw value -> name, for enumerated signals
    names: dict[str, frozenset[str]]  # the choice names each enumerated signal accepts
    cycle: str | None
    cycle_bits: int
    wrap: tuple[tuple[str, int], ...]  # cycle-numbered signals and their width, bits
    brs: bool
    codec: ScalarCodec | None  # None: multiplexed (a buffer), cantools decodes it


def _raw_range(sig) -> tuple[float, float]:
    """What the raw field can hold, in physical units."""
    bits = sig.length - 1 if sig.is_signed else sig.length
    raw_lo, raw_hi = (-(1 << bits), (1 << bits) - 1) if sig.is_signed else (0, (1 << bits) - 1)
    lo, hi = sorted((raw_lo * sig.scale + sig.offset, raw_hi * sig.scale + sig.offset))
    return lo, hi


def _physical_range(sig) -> tuple[float, float]:
    """The DBC's minimum/maximum, else what the raw field can hold."""
    lo, hi = _raw_range(sig)
    return (lo if sig.minimum is None else sig.minimum,
            hi if sig.maximum is None else sig.maximum)


@functools.cache
def _layout(classic: bool | None, name: str) -> _Layout:
    contract = load_contract(classic)
    m = contract.message(name)
    cyc = contract.cycle_signal(m)
    choices = {s.name: {int(k): str(v) for k, v in s.choices.items()}
               for s in m.signals if s.choices}
    return _Layout(
        message=m,
        spec=contract.e2e(name),
        defaults={s.name: str(s.initial) if isinstance(s.initial, NamedSignalValue)
                  else s.initial for s in m.signals if s.raw_initial is not None},
        required=frozenset(s.name for s in m.signals),
        limits={s.name: _physical_range(s) for s in m.signals},
        checked_limits=tuple((s.name, _physical_range(s)) for s in m.signals
                             if not s.choices and _physical_range(s) != _raw_range(s)),
        choices=choices,
        names={k: frozenset(v.values()) for k, v in choices.items()},
        cycle=None if cyc is None else cyc.name,
        cycle_bits=0 if cyc is None else cyc.length,
        wrap=tuple((s.name, s.length) for s in m.signals
                   if s.name in CYCLE_SIGNALS + COMMAND_CYCLE_SIGNALS),
        brs=m.is_fd and str(contract.attribute(m, "CANFD_BRS")) == "1",
        codec=ScalarCodec.for_message(m),
    )


def _checked(lay: _Layout, values: Mapping[str, SignalValue]) -> dict[str, SignalValue]:
    """``values`` as cantools packs them (choice names as str, numbers as Python
    numbers); ValueError naming the message and signal for what the DBC cannot carry."""
    name = lay.message.name
    if values.keys() != lay.required:
        missing = sorted(lay.required - values.keys())
        unknown = sorted(values.keys() - lay.required)
        raise ValueError(f"{name}: " + "; ".join(
            ([f"missing signal(s) {', '.join(missing)}"] if missing else [])
            + ([f"unknown signal(s) {', '.join(unknown)}"] if unknown else [])))
    out: dict[str, SignalValue] = {}
    limits = lay.limits
    for sig, value in values.items():
        kind = type(value)
        if kind is float or kind is int:  # the common case first: this runs per frame
            number = value
        elif kind is str or kind is NamedSignalValue:  # a choice by name
            if str(value) not in lay.names.get(sig, ()):
                raise ValueError(f"{name}.{sig}: {value!r} is not one of its choices")
            out[sig] = str(value)
            continue
        else:  # bool, numpy scalars
            number = int(value) if isinstance(value, int | np.integer) else float(value)
        lo, hi = limits[sig]
        if not lo <= number <= hi:  # also False for NaN
            raise ValueError(f"{name}.{sig}: {value!r} is outside {lo:g}..{hi:g}")
        out[sig] = number
    return out


class Encoder:
    """Physical values -> ``can.Message``, filling alive counter and CRC of control frames.

    Signals with a ``GenSigStartValue`` in the DBC may be left out (flags,
    water level, a heartbeat's NodeId...); all others are required. Cycle
    signals (the frame's cycle, a command's FromCycle and NextStepCycle) are taken
    modulo their range, so pass the unbounded cycle number.
    Pass ``AliveCounter`` yourself only to inject faults; the encoder then
    continues from it.
    """

    def __init__(self, classic: bool | None = False) -> None:
        self.contract = load_contract(classic)
        self._counter: dict[tuple[str, object], int] = {}

    def encode(self, name: str, signals: Mapping[str, SignalValue]) -> can.Message:
        lay = _layout(self.contract.classic, name)
        spec = lay.spec
        values = dict(lay.defaults)
        values.update(signals)
        for sig, bits in lay.wrap:
            if sig in values:
                values[sig] = int(values[sig]) % (1 << bits)
        if spec is not None:
            key = (name, values.get(CYLINDER))
            if COUNTER in signals:
                counter = int(signals[COUNTER]) % spec.counter_modulo
            else:
                last = self._counter.get(key)
                counter = 0 if last is None else (last + 1) % spec.counter_modulo
            self._counter[key] = counter
            values[COUNTER] = counter
            values[CRC] = 0
        m = lay.message
        checked = _checked(lay, values)
        data = bytearray(lay.codec.encode(checked) if lay.codec is not None
                         else m.encode(checked, scaling=True, strict=False))
        if spec is not None:
            data[spec.crc_byte] = e2e_crc(spec, data)
        return can.Message(arbitration_id=m.frame_id, is_extended_id=m.is_extended_frame,
                           is_fd=m.is_fd, bitrate_switch=lay.brs, data=bytes(data))


@dataclass(frozen=True, slots=True)
class Rx:
    """Result of :meth:`Checker.check`: decoded signals, or why the frame was rejected."""

    name: str | None
    signals: dict[str, SignalValue] | None
    reason: str | None = None

    @property
    def ok(self) -> bool:
        return self.reason is None


class Checker:
    """Stateful receive-side checker/decoder for one node.

    ``node``: a DBC node name (``"ECU"``, ``"Host"``, ``"Plant"``, ``"TestCell"``,
    ``"Recorder"``, case-insensitive) to accept only what the DBC says that node
    receives, or None to accept every message. ``max_delta`` overrides the
    DBC's ``E2EMaxDeltaCounter`` (one int for all, or per message name).
    ``window``: the node's :class:`~dbc.plausibility.CycleWindow` (its cylinders
    and the engine's present cycle, which accepted ``EngineState`` frames move
    on); None checks no plausibility. ``confirm_new_streams=False`` acts on a
    cyclic stream's first frame too (a decoder that is not a node: a test).

    Counter state is kept per (message, cylinder). A repeated counter is
    rejected without changing the state; a jump beyond ``max_delta`` is
    rejected and remembered: the stream continues if its next frame follows
    the old counter (the jump was a stray frame) or the remembered one (the
    sender restarted), so a restart costs one frame and a forged frame none.
    """

    def __init__(
        self,
        node: str | None = None,
        *,
        classic: bool | None = False,
        faults: FaultCounters | None = None,
        max_delta: int | Mapping[str, int] | None = None,
        window: CycleWindow | None = None,
        confirm_new_streams: bool = True,
    ) -> None:
        self.contract = load_contract(classic)
        self.faults = faults if faults is not None else FaultCounters()
        self._by_id = {(m.frame_id, m.is_extended_frame): m for m in self.contract.db.messages}
        wanted = None if node is None else node.lower()
        self._subscribed = {
            m.name
            for m in self.contract.db.messages
            if wanted is None or wanted in {r.lower() for r in self.contract.receivers(m)}
        }
        if not self._subscribed:
            raise ValueError(f"node {node!r} receives no message in the DBC")
        self._max_delta = max_delta
        self.window = window
        # Cyclic messages (test-cell commands, heartbeats, temperatures) come again
        # within their period: a new stream of them is believed from its second
        # consistent frame. Per-combustion frames are acted on at once, when plausible.
        self._confirm_first = {m.name for m in self.contract.db.messages
                               if str(self.contract.attribute(m, "SendTrigger")) == "Cyclic"
                               and confirm_new_streams}
        self.unconfirmed = 0  # first frames of new cyclic streams, not acted upon
        # (message, cylinder) -> [last accepted counter, counter of a jump not yet believed]
        self._last: dict[tuple[str, object], list] = {}

    def subscribed(self) -> frozenset[str]:
        return frozenset(self._subscribed)

    def reset(self) -> None:
        """Forget all counter state (the next frame of each sequence is accepted)."""
        self._last.clear()

    def check(
        self, msg: can.Message, expect_cycle: int | CyclePredicate | None = None
    ) -> Rx | None:
        """Check and decode ``msg``.

        ``expect_cycle``: an int (compared modulo the frame's cycle field) or a
        predicate ``(message_name, cylinder, cycle_raw) -> bool``; frames of
        messages without a cycle signal ignore it. Never raises.
        """
        try:
            return self._check(msg, expect_cycle)
        except Exception:  # noqa: BLE001 - garbage must never escape the edge of a node
            return self._reject("decode_error", None)

    def _check(self, msg: can.Message, expect_cycle: int | CyclePredicate | None) -> Rx | None:
        if msg.is_error_frame or msg.is_remote_frame:
            return None
        m = self._by_id.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if m is None:
            return self._reject("unknown_id", None, label=f"0x{msg.arbitration_id:X}")
        if m.name not in self._subscribed:
            return None
        data = bytes(msg.data)
        if len(data) != m.length:
            return self._reject("bad_length", m.name)
        lay = _layout(self.contract.classic, m.name)
        spec = lay.spec
        if spec is not None and data[spec.crc_byte] != e2e_crc(spec, data):
            return self._reject("bad_crc", m.name)
        try:
            signals = (lay.codec.decode(data) if lay.codec is not None
                       else m.decode(data, decode_choices=False, scaling=True))
        except Exception:  # noqa: BLE001 - cantools raises several types
            return self._reject("decode_error", m.name)
        for sig, table in lay.choices.items():  # choice names as plain str
            name = table.get(signals[sig])
            if name is None:  # a value the DBC's table does not have
                return self._reject("implausible", m.name)
            signals[sig] = name
        for sig, (lo, hi) in lay.checked_limits:  # what no sender may send
            if not lo <= signals[sig] <= hi:
                return self._reject("implausible", m.name)
        cylinder = signals.get(CYLINDER)
        window = self.window
        if window is not None and cylinder is not None and (
                not window.cylinder_ok(cylinder) or lay.cycle is not None and not window.cycle_ok(
                    cylinder, int(signals[lay.cycle]), lay.cycle_bits,
                    engine=m.name == ENGINE_STATE)):
            return self._reject("implausible", m.name)
        if expect_cycle is not None and lay.cycle is not None and not _cycle_ok(
                expect_cycle, m.name, cylinder, int(signals[lay.cycle]), lay.cycle_bits):
            return self._reject("unexpected_cycle", m.name)
        if spec is not None:
            reason = self._counter(m.name, cylinder, int(signals[COUNTER]), spec)
            if reason == UNCONFIRMED:
                self.unconfirmed += 1
                return Rx(m.name, None, reason)
            if reason is not None:
                return self._reject(reason, m.name)
        if window is not None and m.name == ENGINE_STATE:
            window.note_engine(cylinder, int(signals[lay.cycle]), lay.cycle_bits)
        return Rx(m.name, signals)

    def _counter(self, name: str, cylinder: object, counter: int, spec: E2ESpec) -> str | None:
        return alive_counter_step(self._last, (name, cylinder), counter, spec.counter_modulo,
                                  self._max_delta_for(name, spec),
                                  confirm_first=name in self._confirm_first)

    def _max_delta_for(self, name: str, spec: E2ESpec) -> int:
        if isinstance(self._max_delta, int):
            return self._max_delta
        if isinstance(self._max_delta, Mapping) and name in self._max_delta:
            return self._max_delta[name]
        return spec.max_delta

    def _reject(self, reason: str, name: str | None, label: str | None = None) -> Rx:
        self.faults.count(reason, label or name)
        return Rx(name, None, reason)


def alive_counter_step(streams: dict, key: object, counter: int, modulo: int,
                       max_delta: int, confirm_first: bool = False) -> str | None:
    """One frame of the alive-counter stream ``key``: None to accept it (the state
    in ``streams`` moves on), else why not (``repeated_counter``, ``stale_counter``,
    or ``unconfirmed``: the first frame of a stream that must first advance).
    ``streams[key]`` is ``[last accepted or None, jump not yet believed or None]``.

    A jump is believed only when the stream goes on from it: the frame after a
    restart follows the jumped-to counter; a stray or forged frame is followed
    by the real stream, which follows the old one. ``confirm_first``: a new
    stream, too, is believed from its second consistent frame on.
    """
    state = streams.get(key)
    if state is None:
        if confirm_first:
            streams[key] = [None, counter]
            return UNCONFIRMED
        streams[key] = [counter, None]
        return None
    last, jumped = state
    follows_jump = jumped is not None and 0 < (counter - jumped) % modulo <= max_delta
    if last is None:  # a stream not confirmed yet
        if follows_jump:
            state[0], state[1] = counter, None
            return None
        state[1] = counter
        return UNCONFIRMED
    delta = (counter - last) % modulo
    if 0 < delta <= max_delta or follows_jump:
        state[0], state[1] = counter, None
        return None
    if delta == 0:
        return "repeated_counter"
    state[1] = counter
    return "stale_counter"


#: Why a stream's first frame is not acted upon yet (not a fault: it is counted apart).
UNCONFIRMED = "unconfirmed"


def _cycle_ok(
    expect: int | CyclePredicate, name: str, cylinder: object, raw: int, bits: int
) -> bool:
    if callable(expect):
        return bool(expect(name, cylinder if isinstance(cylinder, int) else None, raw))
    return raw == int(expect) % (1 << bits)
