"""The XCP slave state machine (ASAM MCD-1 XCP 1.x Part 2): commands in, responses and
DAQ DTOs out. Pure: no bus and no clock; the caller hands it each command's bytes and
triggers the event channels with the time of the event.

Standard commands (Part 2 §1.6.1): CONNECT, DISCONNECT, GET_STATUS, SYNCH,
GET_COMM_MODE_INFO, GET_ID (the A2L name, uploaded from :data:`ID_ADDRESS`), GET_SEED and
UNLOCK (CAL/PAG only, :mod:`dbc.xcp.seedkey`); calibration (§1.6.2): SET_MTA, UPLOAD,
SHORT_UPLOAD, DOWNLOAD; dynamic DAQ (§1.6.4): FREE_DAQ, ALLOC_DAQ, ALLOC_ODT,
ALLOC_ODT_ENTRY, SET_DAQ_PTR, WRITE_DAQ, SET_DAQ_LIST_MODE, START_STOP_DAQ_LIST,
START_STOP_SYNCH, GET_DAQ_PROCESSOR_INFO, GET_DAQ_RESOLUTION_INFO. Not supported: block
modes, page switching, programming, STIM, DAQ timestamps and PID_OFF (SET_DAQ_LIST_MODE
refuses them with ERR_MODE_NOT_VALID), bit-wise ODT entries.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable
from dataclasses import dataclass, field

from dbc.xcp.memory import XcpMemoryError, XcpMemoryMap
from dbc.xcp.protocol import (
    NO_BIT_OFFSET,
    SESSION_DAQ_RUNNING,
    XcpCmd,
    XcpErr,
    XcpResource,
    comm_mode_info_response,
    connect_response,
    daq_processor_info_response,
    daq_resolution_info_response,
    error,
    positive,
    status_response,
)
from dbc.xcp.seedkey import BENCH_SECRET, SEED_BYTES, xcp_key

#: Where GET_ID leaves the identification for the master's UPLOAD (outside every map).
ID_ADDRESS = 0xFFFF0000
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


class _Refused(Exception):
    def __init__(self, code: XcpErr):
        self.code = code


class XcpSlave:
    """One XCP slave over one memory map. :meth:`on_command` answers a CTO (``b""``
    when the slave stays silent: any command but CONNECT while disconnected);
    :meth:`on_event` returns the DTOs of the running DAQ lists bound to a channel."""

    def __init__(self, memory: XcpMemoryMap, ident: str, events: list[XcpEventChannel],
                 max_cto: int = 8, max_dto: int = 8, secret: bytes = BENCH_SECRET,
                 seed_source: Callable[[int], bytes] = os.urandom):
        self.memory, self.ident, self.events = memory, ident, list(events)
        self.max_cto, self.max_dto = max_cto, max_dto
        self.secret, self.seed_source = secret, seed_source
        self.connected = False
        self.event_times: dict[int, float] = {}
        self._reset()
        self._handlers = {
            XcpCmd.DISCONNECT: self._disconnect, XcpCmd.GET_STATUS: self._get_status,
            XcpCmd.SYNCH: lambda d: error(XcpErr.ERR_CMD_SYNCH),
            XcpCmd.GET_COMM_MODE_INFO: lambda d: comm_mode_info_response(),
            XcpCmd.GET_ID: self._get_id, XcpCmd.GET_SEED: self._get_seed,
            XcpCmd.UNLOCK: self._unlock, XcpCmd.SET_MTA: self._set_mta,
            XcpCmd.UPLOAD: self._upload, XcpCmd.SHORT_UPLOAD: self._short_upload,
            XcpCmd.DOWNLOAD: self._download, XcpCmd.FREE_DAQ: self._free_daq,
            XcpCmd.ALLOC_DAQ: self._alloc_daq, XcpCmd.ALLOC_ODT: self._alloc_odt,
            XcpCmd.ALLOC_ODT_ENTRY: self._alloc_odt_entry,
            XcpCmd.SET_DAQ_PTR: self._set_daq_ptr, XcpCmd.WRITE_DAQ: self._write_daq,
            XcpCmd.SET_DAQ_LIST_MODE: self._set_daq_list_mode,
            XcpCmd.START_STOP_DAQ_LIST: self._start_stop_daq_list,
            XcpCmd.START_STOP_SYNCH: self._start_stop_synch,
            XcpCmd.GET_DAQ_PROCESSOR_INFO: lambda d: daq_processor_info_response(
                MAX_DAQ_LISTS, len(self.events)),
            XcpCmd.GET_DAQ_RESOLUTION_INFO: lambda d: daq_resolution_info_response(
                self.max_dto - 1),
        }

    def _reset(self) -> None:
        self.protection = int(XcpResource.CAL_PAG)
        self.seed: tuple[int, bytes] | None = None
        self.mta = 0
        self.identification = b""
        self.daq: list[_DaqList] = []
        self.alloc_stage = "free"
        self.daq_ptr: list[int] | None = None

    # -- dispatch ---------------------------------------------------------------------

    def on_command(self, data: bytes) -> bytes:
        """The response (or ERR packet) to one command packet."""
        if not data:
            return b""
        if data[0] == XcpCmd.CONNECT:
            if len(data) < 2:
                return error(XcpErr.ERR_CMD_SYNTAX)
            if not self.connected:
                self._reset()
            self.connected = True
            return connect_response(XcpResource.CAL_PAG | XcpResource.DAQ,
                                    self.max_cto, self.max_dto)
        if not self.connected:
            return b""
        handler = self._handlers.get(data[0])
        if handler is None:
            return error(XcpErr.ERR_CMD_UNKNOWN)
        try:
            return handler(bytes(data))
        except _Refused as refused:
            return error(refused.code)
        except XcpMemoryError as refused:
            return error(refused.code)
        except struct.error:
            return error(XcpErr.ERR_CMD_SYNTAX)

    def on_event(self, channel: int, timestamp: float) -> list[bytes]:
        """Trigger event channel ``channel`` at ``timestamp`` (seconds, the caller's
        clock; kept in :attr:`event_times`, DTOs carry no timestamp): the DTOs of every
        running list bound to it whose prescaler is due, one per ODT, PID first."""
        self.event_times[channel] = timestamp
        dtos = []
        for number, daq in enumerate(self.daq):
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

    # -- session and protection ---------------------------------------------------------

    def _disconnect(self, data: bytes) -> bytes:
        self.connected = False
        self._reset()
        return positive()

    def _get_status(self, data: bytes) -> bytes:
        running = any(d.running for d in self.daq)
        return status_response(SESSION_DAQ_RUNNING if running else 0, self.protection)

    def _get_id(self, data: bytes) -> bytes:
        kind = data[1] if len(data) > 1 else None
        if kind is None:
            raise _Refused(XcpErr.ERR_CMD_SYNTAX)
        self.identification = self.ident.encode("ascii") if kind in (0, 1) else b""
        self.mta = ID_ADDRESS
        return positive(struct.pack("<BHI", 0, 0, len(self.identification)))

    def _get_seed(self, data: bytes) -> bytes:
        mode, resource = struct.unpack_from("<BB", data, 1)
        if mode != 0:
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)  # the seed always fits one packet
        if resource not in tuple(XcpResource):
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        if not self.protection & resource:
            self.seed = None
            return positive(bytes([0]))
        seed = bytes(self.seed_source(SEED_BYTES))
        self.seed = (resource, seed)
        return positive(bytes([len(seed)]) + seed)

    def _unlock(self, data: bytes) -> bytes:
        length = data[1] if len(data) > 1 else None
        if length is None or len(data) < 2 + length:
            raise _Refused(XcpErr.ERR_CMD_SYNTAX)
        if self.seed is None:
            raise _Refused(XcpErr.ERR_SEQUENCE)
        resource, seed = self.seed
        self.seed = None
        if data[2:2 + length] != xcp_key(seed, resource, self.secret):
            self.connected = False  # Part 2 §1.6.1.8: a wrong key ends the session
            self._reset()
            raise _Refused(XcpErr.ERR_ACCESS_LOCKED)
        self.protection &= ~resource
        return positive(bytes([self.protection]))

    # -- memory -------------------------------------------------------------------------

    def _read(self, address: int, length: int) -> bytes:
        if length < 1 or length > self.max_cto - 1:
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        if address >= ID_ADDRESS and address + length <= ID_ADDRESS + len(self.identification):
            off = address - ID_ADDRESS
            return self.identification[off:off + length]
        return self.memory.read(address, length)

    def _set_mta(self, data: bytes) -> bytes:
        ext, address = struct.unpack_from("<BI", data, 3)
        if ext:
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        self.mta = address
        return positive()

    def _upload(self, data: bytes) -> bytes:
        length = struct.unpack_from("<B", data, 1)[0]
        out = self._read(self.mta, length)
        self.mta += length
        return positive(out)

    def _short_upload(self, data: bytes) -> bytes:
        length, _, ext, address = struct.unpack_from("<BBBI", data, 1)
        if ext:
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        out = self._read(address, length)
        self.mta = address + length
        return positive(out)

    def _download(self, data: bytes) -> bytes:
        length = struct.unpack_from("<B", data, 1)[0]
        if length < 1 or length > self.max_cto - 2 or len(data) < 2 + length:
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        if self.protection & XcpResource.CAL_PAG:
            raise _Refused(XcpErr.ERR_ACCESS_LOCKED)
        self.memory.write(self.mta, data[2:2 + length])
        self.mta += length
        return positive()

    # -- dynamic DAQ --------------------------------------------------------------------

    def _first_pid(self, number: int) -> int:
        return sum(len(d.odts) for d in self.daq[:number])

    def _list(self, number: int) -> _DaqList:
        if number >= len(self.daq):
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        return self.daq[number]

    def _not_running(self) -> None:
        if any(d.running for d in self.daq):
            raise _Refused(XcpErr.ERR_DAQ_ACTIVE)

    def _free_daq(self, data: bytes) -> bytes:
        self.daq, self.alloc_stage, self.daq_ptr = [], "free", None
        return positive()

    def _alloc_daq(self, data: bytes) -> bytes:
        count = struct.unpack_from("<H", data, 2)[0]
        if self.alloc_stage != "free" or self.daq:
            raise _Refused(XcpErr.ERR_SEQUENCE)  # FREE_DAQ first, ALLOC_DAQ once
        if count > MAX_DAQ_LISTS:
            raise _Refused(XcpErr.ERR_MEMORY_OVERFLOW)
        self.daq = [_DaqList() for _ in range(count)]
        self.alloc_stage = "daq"
        return positive()

    def _alloc_odt(self, data: bytes) -> bytes:
        number, count = struct.unpack_from("<HB", data, 2)
        if self.alloc_stage not in ("daq", "odt"):
            raise _Refused(XcpErr.ERR_SEQUENCE)
        daq = self._list(number)
        if daq.odts or sum(len(d.odts) for d in self.daq) + count > MAX_ODTS:
            raise _Refused(XcpErr.ERR_MEMORY_OVERFLOW if not daq.odts else XcpErr.ERR_SEQUENCE)
        daq.odts = [[] for _ in range(count)]
        self.alloc_stage = "odt"
        return positive()

    def _alloc_odt_entry(self, data: bytes) -> bytes:
        number, odt, count = struct.unpack_from("<HBB", data, 2)
        if self.alloc_stage not in ("odt", "entry"):
            raise _Refused(XcpErr.ERR_SEQUENCE)
        daq = self._list(number)
        if odt >= len(daq.odts):
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        total = sum(len(o) for d in self.daq for o in d.odts)
        if total + count > MAX_ODT_ENTRIES or count > self.max_dto - 1:
            raise _Refused(XcpErr.ERR_MEMORY_OVERFLOW)
        daq.odts[odt] = [(0, 0)] * count
        self.alloc_stage = "entry"
        return positive()

    def _set_daq_ptr(self, data: bytes) -> bytes:
        number, odt, entry = struct.unpack_from("<HBB", data, 2)
        daq = self._list(number)
        if daq.running:
            raise _Refused(XcpErr.ERR_DAQ_ACTIVE)
        if odt >= len(daq.odts) or entry >= len(daq.odts[odt]):
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        self.daq_ptr = [number, odt, entry]
        return positive()

    def _write_daq(self, data: bytes) -> bytes:
        bit, size, ext, address = struct.unpack_from("<BBBI", data, 1)
        if self.daq_ptr is None:
            raise _Refused(XcpErr.ERR_SEQUENCE)
        number, odt, entry = self.daq_ptr
        entries = self.daq[number].odts[odt]
        if entry >= len(entries):
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)  # past the ODT's last entry
        if bit != NO_BIT_OFFSET or ext or size < 1:
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        used = sum(n for k, (_, n) in enumerate(entries) if k != entry)
        if used + size > self.max_dto - 1:
            raise _Refused(XcpErr.ERR_DAQ_CONFIG)  # the ODT would not fit one DTO
        self.memory.read(address, size)  # every byte mapped, or ERR_ACCESS_DENIED
        entries[entry] = (address, size)
        self.daq_ptr[2] += 1
        return positive()

    def _set_daq_list_mode(self, data: bytes) -> bytes:
        mode, number, event, prescaler, _priority = struct.unpack_from("<BHHBB", data, 1)
        daq = self._list(number)
        if daq.running:
            raise _Refused(XcpErr.ERR_DAQ_ACTIVE)
        if mode & ~0x01:  # DIRECTION (STIM), TIMESTAMP, PID_OFF: not supported
            raise _Refused(XcpErr.ERR_MODE_NOT_VALID)
        if event >= len(self.events) or prescaler < 1:
            raise _Refused(XcpErr.ERR_OUT_OF_RANGE)
        daq.event, daq.prescaler, daq.countdown = event, prescaler, prescaler
        return positive()

    def _start_stop_daq_list(self, data: bytes) -> bytes:
        mode, number = struct.unpack_from("<BH", data, 1)
        daq = self._list(number)
        if mode > 2:
            raise _Refused(XcpErr.ERR_MODE_NOT_VALID)
        if mode and (daq.event is None or not daq.odts
                     or any(n == 0 for o in daq.odts for _, n in o)):
            raise _Refused(XcpErr.ERR_DAQ_CONFIG)  # no event, or an entry never written
        if mode == 0:
            daq.running = daq.selected = False
        elif mode == 1:
            daq.running, daq.countdown = True, daq.prescaler
        else:
            daq.selected = True
        return positive(bytes([self._first_pid(number)]))

    def _start_stop_synch(self, data: bytes) -> bytes:
        mode = struct.unpack_from("<B", data, 1)[0]
        if mode > 2:
            raise _Refused(XcpErr.ERR_MODE_NOT_VALID)
        for daq in self.daq:
            if mode == 0:
                daq.running = False
            elif daq.selected:
                daq.running = mode == 1
                daq.countdown = daq.prescaler
            daq.selected = False
        return positive()
