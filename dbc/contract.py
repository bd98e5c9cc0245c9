"""The CAN contract: load ``ionspark.dbc`` and say which message plays which role.

Roles come from the DBC's own attributes, not from Python tables:

* ``BufferKind`` ("ion"/"pressure") marks buffer messages; ``VFrameFormat``
  tells the CAN FD variant from the classic one (cantools ``is_fd``);
  ``SampleAngle0``/``SampleAngleStep`` give the crank angle of each sample.
* ``E2EDataID`` / ``E2EMaxDeltaCounter`` configure the E2E protection of the
  messages that carry ``Crc`` and ``AliveCounter`` signals.
* ``SendTrigger`` ("Cyclic"/"Combustion") and ``GenMsgCycleTime`` give the
  schedule used by the bus-load calculation.
* ``GenSigStartValue`` marks the signals an encoder may leave out.
* A buffer's own E2E (``AliveCounter`` and ``BufferCrc``) is either in its
  segments (CAN FD: spare bytes) or in a check message whose ``BufferCheckOf``
  names the buffer message (classic).

Both bus variants live in one file. ``load_database(classic)`` returns the
messages of one variant (the other variant's buffer messages removed, so a
node cannot mix them); ``load_database(None)`` returns the whole file.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cantools
import numpy as np
from cantools.database.can import Database, Message, Signal

from .fastpath import SampleCodec

DBC_PATH = Path(__file__).with_name("ionspark.dbc")

#: Signal names the contract relies on (names, never positions).
CYLINDER = "Cylinder"
#: The message that carries the engine's present cycle (the crank trigger of a combustion).
ENGINE_STATE = "EngineState"
CYCLE_SIGNALS = ("Cycle", "CycleLow")
#: Cycle numbers of the test cell's commands: on the bus modulo their field, like the cycle
#: counter, but not the cycle of the frame itself.
COMMAND_CYCLE_SIGNALS = ("FromCycle", "NextStepCycle")
CRC = "Crc"
COUNTER = "AliveCounter"
BUFFER_CRC = "BufferCrc"
BUFFER_KINDS = ("ion", "pressure")


@functools.cache
def _full_database() -> Database:
    return cantools.database.load_file(str(DBC_PATH), strict=True)


def _attribute(db: Database, message: Message, name: str) -> object:
    """A BO_ attribute of ``message`` (definition default if unset; ENUM as its name)."""
    definition = db.dbc.attribute_definitions[name]
    attrs = message.dbc.attributes if message.dbc is not None else {}
    value = attrs[name].value if name in attrs else definition.default_value
    if definition.type_name == "ENUM" and isinstance(value, int):
        value = definition.choices[value]
    return value


@functools.cache
def load_database(classic: bool | None = False) -> Database:
    """The cantools database of one bus variant (cached).

    ``classic=False``: CAN FD buffers (``IonBuffer``, ``PressureBuffer``);
    ``classic=True``: 8-byte buffers (``IonBufferClassic``...); ``None``: every
    message of the file (for a recorder or ``cantools decode``).
    """
    full = _full_database()
    if classic is None:
        return full
    buffers = {m.name: m for m in full.messages if _attribute(full, m, "BufferKind") != "none"}

    def in_variant(m: Message) -> bool:
        if m.name in buffers:
            return m.is_fd != classic
        checked = _attribute(full, m, "BufferCheckOf")
        return not checked or buffers[str(checked)].is_fd != classic

    keep = [m for m in full.messages if in_variant(m)]
    return Database(
        messages=keep,
        nodes=full.nodes,
        buses=full.buses,
        version=full.version,
        dbc_specifics=full.dbc,
        strict=True,
    )


@dataclass(frozen=True)
class BufferCheckSpec:
    """The E2E of a whole buffer: an alive counter and a CRC-32 over its segments.

    ``message`` is None when both signals sit in every segment (CAN FD: the
    signals are the buffer message's own); else it is the check frame that
    follows the segments (classic) and carries them, with its own E2E.
    """

    data_id: int
    counter: Signal
    crc: Signal
    max_delta: int
    message: Message | None = None

    @property
    def counter_modulo(self) -> int:
        return 1 << self.counter.length


@dataclass(frozen=True)
class BufferSpec:
    """One buffer message: its kind, variant, codec, sample angles and E2E check."""

    kind: str
    message: Message
    codec: SampleCodec
    angle0: float
    angle_step: float
    check: BufferCheckSpec

    @property
    def name(self) -> str:
        return self.message.name

    @property
    def classic(self) -> bool:
        return not self.message.is_fd

    @property
    def n_samples(self) -> int:
        return self.codec.n_samples

    @property
    def n_segments(self) -> int:
        return len(self.codec.segments)

    @property
    def cycle_signal(self) -> Signal:
        return self.codec.cycle

    def angles(self) -> np.ndarray:
        """Crank angle of each sample, deg ATDC."""
        return self.angle0 + self.angle_step * np.arange(self.n_samples)


@dataclass(frozen=True)
class E2ESpec:
    """E2E protection of one control message (read from the DBC)."""

    data_id: int
    crc_byte: int
    counter: Signal
    max_delta: int

    @property
    def counter_modulo(self) -> int:
        return 1 << self.counter.length


class Contract:
    """Roles of the DBC's messages for one bus variant. Get one with :func:`load_contract`."""

    def __init__(self, classic: bool | None = False) -> None:
        self.classic = classic
        self.db = load_database(classic)
        full = _full_database()
        self._buffers: dict[int, BufferSpec] = {}
        self._checks: dict[int, BufferSpec] = {}  # check frame id -> the buffer it checks
        self._e2e: dict[str, E2ESpec] = {}
        check_of = {str(_attribute(full, m, "BufferCheckOf")): m for m in self.db.messages
                    if _attribute(full, m, "BufferCheckOf")}
        for m in self.db.messages:
            kind = _attribute(full, m, "BufferKind")
            if kind != "none":
                codec = SampleCodec(m, CYLINDER, _cycle_name(m))
                a0 = float(_attribute(full, m, "SampleAngle0"))
                step = float(_attribute(full, m, "SampleAngleStep"))
                check = _buffer_check_spec(full, m, check_of.get(m.name))
                spec = BufferSpec(str(kind), m, codec, a0, step, check)
                self._buffers[m.frame_id] = spec
                if check.message is not None:
                    self._checks[check.message.frame_id] = spec
            names = {s.name for s in m.signals}
            if CRC in names:
                self._e2e[m.name] = _e2e_spec(full, m)
        self._check_scaling()

    # ---------------------------------------------------------------- lookup
    def message(self, name_or_id: str | int) -> Message:
        if isinstance(name_or_id, str):
            return self.db.get_message_by_name(name_or_id)
        return self.db.get_message_by_frame_id(name_or_id)

    def signal_range(self, message: str, signal: str) -> tuple[float, float]:
        """The physical range [minimum, maximum] the DBC gives ``message.signal``."""
        s = self.message(message).get_signal_by_name(signal)
        return float(s.minimum), float(s.maximum)

    def buffer(self, kind: str, classic: bool | None = None) -> BufferSpec:
        """The buffer message of ``kind`` for this variant (or the one named by ``classic``)."""
        want = self.classic if classic is None else classic
        for spec in self._buffers.values():
            if spec.kind == kind and (want is None or spec.classic == want):
                return spec
        raise KeyError(f"no {kind!r} buffer message for classic={want}")

    def buffer_for_id(self, frame_id: int) -> BufferSpec | None:
        return self._buffers.get(frame_id)

    def buffer_check_for_id(self, frame_id: int) -> BufferSpec | None:
        """The buffer a check frame (``*ClassicCheck``) belongs to, if it is one."""
        return self._checks.get(frame_id)

    @property
    def buffers(self) -> tuple[BufferSpec, ...]:
        return tuple(self._buffers.values())

    def e2e(self, name: str) -> E2ESpec | None:
        """E2E configuration of message ``name``, or None if it is not protected."""
        return self._e2e.get(name)

    def heartbeat(self, node: str) -> Message:
        """The heartbeat message sent by ``node`` ("plant", "ECU", ...; case-insensitive)."""
        for m in self.db.messages:
            if m.name.startswith("Heartbeat") and [s.lower() for s in m.senders] == [node.lower()]:
                return m
        raise KeyError(f"no heartbeat message for node {node!r}")

    def cycle_signal(self, message: Message) -> Signal | None:
        """The cycle-counter signal of ``message`` (``Cycle``/``CycleLow``), if any."""
        for name in CYCLE_SIGNALS:
            if any(s.name == name for s in message.signals):
                return message.get_signal_by_name(name)
        return None

    def attribute(self, message: Message, name: str) -> object:
        return _attribute(_full_database(), message, name)

    def receivers(self, message: Message) -> set[str]:
        """Every node named as a receiver of any of the message's signals."""
        return {r for s in message.signals for r in s.receivers}

    # ---------------------------------------------------------------- scaling
    def scaling(self, kind: str) -> tuple[float, float, int]:
        """``(factor, offset, max_count)`` of the samples of ``kind`` (from the DBC)."""
        codec = next(b.codec for b in self._buffers.values() if b.kind == kind)
        return codec.scale, codec.offset, codec.max_count

    def _check_scaling(self) -> None:
        """Variants of one kind must agree on scaling, sample count and angles."""
        for kind in BUFFER_KINDS:
            found = {
                (
                    b.codec.scale,
                    b.codec.offset,
                    b.codec.max_count,
                    b.n_samples,
                    b.angle0,
                    b.angle_step,
                )
                for b in self._buffers.values()
                if b.kind == kind
            }
            if len(found) != 1:
                raise ValueError(f"{kind} buffer variants disagree: {found}")


@functools.cache
def load_contract(classic: bool | None = False) -> Contract:
    """The (cached) :class:`Contract` of one bus variant; ``None`` for the whole file."""
    return Contract(classic)


def _cycle_name(message: Message) -> str:
    for name in CYCLE_SIGNALS:
        if any(s.name == name for s in message.signals):
            return name
    raise ValueError(f"{message.name} has no cycle signal")


def _buffer_check_spec(db: Database, m: Message, check: Message | None) -> BufferCheckSpec:
    """Where a buffer's counter and CRC-32 are: in its segments, else in ``check``."""
    carrier = m if check is None else check
    names = {s.name for s in carrier.signals}
    if not {COUNTER, BUFFER_CRC} <= names:
        raise ValueError(f"{m.name}: no {COUNTER}/{BUFFER_CRC} in the buffer or a check message")
    counter, crc = carrier.get_signal_by_name(COUNTER), carrier.get_signal_by_name(BUFFER_CRC)
    if check is None and (counter.start % 8 or counter.length != 4 or crc.start % 8
                          or crc.length != 32 or counter.multiplexer_ids or crc.multiplexer_ids):
        raise ValueError(f"{m.name}: an in-segment buffer check needs a 4-bit counter in the low "
                         "nibble of a byte and a byte-aligned 32-bit CRC in every segment")
    return BufferCheckSpec(
        data_id=int(_attribute(db, carrier, "E2EDataID")),
        counter=counter,
        crc=crc,
        max_delta=int(_attribute(db, carrier, "E2EMaxDeltaCounter")),
        message=check,
    )


def _e2e_spec(db: Database, m: Message) -> E2ESpec:
    crc = m.get_signal_by_name(CRC)
    if crc.length != 8 or crc.start % 8 or crc.byte_order != "little_endian":
        raise ValueError(f"{m.name}: the CRC must be one whole byte")
    if m.dbc is None or "E2EDataID" not in m.dbc.attributes:
        raise ValueError(f"{m.name}: E2E message without an explicit E2EDataID attribute")
    return E2ESpec(
        data_id=int(_attribute(db, m, "E2EDataID")),
        crc_byte=crc.start // 8,
        counter=m.get_signal_by_name(COUNTER),
        max_delta=int(_attribute(db, m, "E2EMaxDeltaCounter")),
    )
