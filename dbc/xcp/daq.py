"""Dynamic DAQ (ASAM MCD-1 XCP Part 2 §1.6.4): the DAQ lists a master allocates
(FREE_DAQ, ALLOC_DAQ, ALLOC_ODT, ALLOC_ODT_ENTRY, in that order), fills (SET_DAQ_PTR,
WRITE_DAQ), binds to an event channel (SET_DAQ_LIST_MODE) and starts
(START_STOP_DAQ_LIST, START_STOP_SYNCH); and the DTOs an event produces. Identification
field "absolute ODT number": a list's first PID is the count of ODTs before it.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from dbc.xcp.memory import XcpMemoryMap
from dbc.xcp.protocol import NO_BIT_OFFSET, XcpErr, XcpRefused, positive

#: Dynamic DAQ limits: lists, ODTs in all (absolute PIDs 0..0xFB), ODT entries in all.
MAX_DAQ_LISTS = 16
MAX_ODTS = 0xFC
MAX_ODT_ENTRIES = 512
#: The period of an engine node's time event (ms).
TIME_EVENT_MS = 10


@dataclass(frozen=True)
class XcpEventChannel:
    """A DAQ event channel: its A2L name and short name (at most 8 characters), its
    period in ms (0: not periodic, e.g. one per combustion) and what triggers it."""

    name: str
    short_name: str
    cycle_ms: int
    description: str


def engine_event_channels(cylinders: int) -> list[XcpEventChannel]:
    """The event channels of an engine node: channel k-1 fires at each combustion of
    cylinder k (k = 1..cylinders), the last one every :data:`TIME_EVENT_MS` ms."""
    return [XcpEventChannel(f"combustion_cyl{k}", f"cyl{k}", 0,
                            f"each combustion of cylinder {k}")
            for k in range(1, cylinders + 1)] + [
        XcpEventChannel(f"time_{TIME_EVENT_MS}ms", f"t{TIME_EVENT_MS}ms", TIME_EVENT_MS,
                        f"every {TIME_EVENT_MS} ms")]


@dataclass
class _DaqList:
    odts: list[list[tuple[int, int]]] = field(default_factory=list)  # (address, size)
    event: int | None = None
    prescaler: int = 1
    countdown: int = 1
    selected: bool = False
    running: bool = False


class XcpDaq:
    """The DAQ lists of one session. Each command method takes the command packet
    and returns its positive response, or raises :class:`dbc.xcp.protocol.XcpRefused`."""

    def __init__(self, memory: XcpMemoryMap, max_dto: int, event_count: int):
        self.memory, self.max_dto, self.event_count = memory, max_dto, event_count
        self.lists: list[_DaqList] = []
        self.alloc_stage = "free"
        self.daq_ptr: list[int] | None = None

    @property
    def running(self) -> bool:
        return any(d.running for d in self.lists)

    def dtos(self, channel: int) -> list[bytes]:
        """The DTOs of every running list bound to ``channel`` whose prescaler is
        due, one per ODT, its absolute PID first."""
        dtos = []
        for number, daq in enumerate(self.lists):
            if not (daq.running and daq.event == channel):
                continue
            daq.countdown -= 1
            if daq.countdown > 0:
                continue
            daq.countdown = daq.prescaler
            first = self._first_pid(number)
            for k, odt in enumerate(daq.odts):
                payload = b"".join(self.memory.read(a, n) for a, n in odt if n)
                dtos.append(bytes([first + k]) + payload)
        return dtos

    def _first_pid(self, number: int) -> int:
        return sum(len(d.odts) for d in self.lists[:number])

    def _list(self, number: int) -> _DaqList:
        if number >= len(self.lists):
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        return self.lists[number]

    def free_daq(self, data: bytes) -> bytes:
        self.lists, self.alloc_stage, self.daq_ptr = [], "free", None
        return positive()

    def alloc_daq(self, data: bytes) -> bytes:
        count = struct.unpack_from("<H", data, 2)[0]
        if self.alloc_stage != "free" or self.lists:
            raise XcpRefused(XcpErr.ERR_SEQUENCE)  # FREE_DAQ first, ALLOC_DAQ once
        if count > MAX_DAQ_LISTS:
            raise XcpRefused(XcpErr.ERR_MEMORY_OVERFLOW)
        self.lists = [_DaqList() for _ in range(count)]
        self.alloc_stage = "daq"
        return positive()

    def alloc_odt(self, data: bytes) -> bytes:
        number, count = struct.unpack_from("<HB", data, 2)
        if self.alloc_stage not in ("daq", "odt"):
            raise XcpRefused(XcpErr.ERR_SEQUENCE)
        daq = self._list(number)
        if daq.odts or sum(len(d.odts) for d in self.lists) + count > MAX_ODTS:
            raise XcpRefused(XcpErr.ERR_MEMORY_OVERFLOW if not daq.odts else XcpErr.ERR_SEQUENCE)
        daq.odts = [[] for _ in range(count)]
        self.alloc_stage = "odt"
        return positive()

    def alloc_odt_entry(self, data: bytes) -> bytes:
        number, odt, count = struct.unpack_from("<HBB", data, 2)
        if self.alloc_stage not in ("odt", "entry"):
            raise XcpRefused(XcpErr.ERR_SEQUENCE)
        daq = self._list(number)
        if odt >= len(daq.odts):
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        total = sum(len(o) for d in self.lists for o in d.odts)
        if total + count > MAX_ODT_ENTRIES or count > self.max_dto - 1:
            raise XcpRefused(XcpErr.ERR_MEMORY_OVERFLOW)
        daq.odts[odt] = [(0, 0)] * count
        self.alloc_stage = "entry"
        return positive()

    def set_daq_ptr(self, data: bytes) -> bytes:
        number, odt, entry = struct.unpack_from("<HBB", data, 2)
        daq = self._list(number)
        if daq.running:
            raise XcpRefused(XcpErr.ERR_DAQ_ACTIVE)
        if odt >= len(daq.odts) or entry >= len(daq.odts[odt]):
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        self.daq_ptr = [number, odt, entry]
        return positive()

    def write_daq(self, data: bytes) -> bytes:
        bit, size, ext, address = struct.unpack_from("<BBBI", data, 1)
        if self.daq_ptr is None:
            raise XcpRefused(XcpErr.ERR_SEQUENCE)
        number, odt, entry = self.daq_ptr
        entries = self.lists[number].odts[odt]
        if entry >= len(entries):
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)  # past the ODT's last entry
        if bit != NO_BIT_OFFSET or ext or size < 1:
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        used = sum(n for k, (_, n) in enumerate(entries) if k != entry)
        if used + size > self.max_dto - 1:
            raise XcpRefused(XcpErr.ERR_DAQ_CONFIG)  # the ODT would not fit one DTO
        self.memory.read(address, size)  # every byte mapped, or ERR_ACCESS_DENIED
        entries[entry] = (address, size)
        self.daq_ptr[2] += 1
        return positive()

    def set_daq_list_mode(self, data: bytes) -> bytes:
        mode, number, event, prescaler, _priority = struct.unpack_from("<BHHBB", data, 1)
        daq = self._list(number)
        if daq.running:
            raise XcpRefused(XcpErr.ERR_DAQ_ACTIVE)
        if mode & ~0x01:  # DIRECTION (STIM), TIMESTAMP, PID_OFF: not supported
            raise XcpRefused(XcpErr.ERR_MODE_NOT_VALID)
        if event >= self.event_count or prescaler < 1:
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        daq.event, daq.prescaler, daq.countdown = event, prescaler, prescaler
        return positive()

    def start_stop_daq_list(self, data: bytes) -> bytes:
        mode, number = struct.unpack_from("<BH", data, 1)
        daq = self._list(number)
        if mode > 2:
            raise XcpRefused(XcpErr.ERR_MODE_NOT_VALID)
        if mode and (daq.event is None or not daq.odts
                     or any(n == 0 for o in daq.odts for _, n in o)):
            raise XcpRefused(XcpErr.ERR_DAQ_CONFIG)  # no event, or an entry never written
        if mode == 0:
            daq.running = daq.selected = False
        elif mode == 1:
            daq.running, daq.countdown = True, daq.prescaler
        else:
            daq.selected = True
        return positive(bytes([self._first_pid(number)]))

    def start_stop_synch(self, data: bytes) -> bytes:
        mode = struct.unpack_from("<B", data, 1)[0]
        if mode > 2:
            raise XcpRefused(XcpErr.ERR_MODE_NOT_VALID)
        for daq in self.lists:
            if mode == 0:
                daq.running = False
            elif daq.selected:
                daq.running = mode == 1
                daq.countdown = daq.prescaler
            daq.selected = False
        return positive()
