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

from dbc.xcp.daq import MAX_DAQ_LISTS, XcpDaq, XcpEventChannel
from dbc.xcp.memory import XcpMemoryMap
from dbc.xcp.protocol import (
    SESSION_DAQ_RUNNING,
    XcpCmd,
    XcpErr,
    XcpRefused,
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
_DAQ_COMMANDS = {c: c.name.lower() for c in (
    XcpCmd.FREE_DAQ, XcpCmd.ALLOC_DAQ, XcpCmd.ALLOC_ODT, XcpCmd.ALLOC_ODT_ENTRY,
    XcpCmd.SET_DAQ_PTR, XcpCmd.WRITE_DAQ, XcpCmd.SET_DAQ_LIST_MODE,
    XcpCmd.START_STOP_DAQ_LIST, XcpCmd.START_STOP_SYNCH)}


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
            XcpCmd.DOWNLOAD: self._download,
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
        self.daq = XcpDaq(self.memory, self.max_dto, len(self.events))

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
        if data[0] in _DAQ_COMMANDS:  # the session's DAQ lists (replaced at each reset)
            handler = getattr(self.daq, _DAQ_COMMANDS[data[0]])
        if handler is None:
            return error(XcpErr.ERR_CMD_UNKNOWN)
        try:
            return handler(bytes(data))
        except XcpRefused as refused:
            return error(refused.code)
        except struct.error:
            return error(XcpErr.ERR_CMD_SYNTAX)

    def on_event(self, channel: int, timestamp: float) -> list[bytes]:
        """Trigger event channel ``channel`` at ``timestamp`` (seconds, the caller's
        clock; kept in :attr:`event_times`, DTOs carry no timestamp): the DTOs of the
        running DAQ lists bound to it (:meth:`dbc.xcp.daq.XcpDaq.dtos`)."""
        self.event_times[channel] = timestamp
        return self.daq.dtos(channel)

    # -- session and protection ---------------------------------------------------------

    def _disconnect(self, data: bytes) -> bytes:
        self.connected = False
        self._reset()
        return positive()

    def _get_status(self, data: bytes) -> bytes:
        running = SESSION_DAQ_RUNNING if self.daq.running else 0
        return status_response(running, self.protection)

    def _get_id(self, data: bytes) -> bytes:
        kind = data[1] if len(data) > 1 else None
        if kind is None:
            raise XcpRefused(XcpErr.ERR_CMD_SYNTAX)
        self.identification = self.ident.encode("ascii") if kind in (0, 1) else b""
        self.mta = ID_ADDRESS
        return positive(struct.pack("<BHI", 0, 0, len(self.identification)))

    def _get_seed(self, data: bytes) -> bytes:
        mode, resource = struct.unpack_from("<BB", data, 1)
        if mode != 0:
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)  # the seed always fits one packet
        if resource not in tuple(XcpResource):
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        if not self.protection & resource:
            self.seed = None
            return positive(bytes([0]))
        seed = bytes(self.seed_source(SEED_BYTES))
        self.seed = (resource, seed)
        return positive(bytes([len(seed)]) + seed)

    def _unlock(self, data: bytes) -> bytes:
        length = data[1] if len(data) > 1 else None
        if length is None or len(data) < 2 + length:
            raise XcpRefused(XcpErr.ERR_CMD_SYNTAX)
        if self.seed is None:
            raise XcpRefused(XcpErr.ERR_SEQUENCE)
        resource, seed = self.seed
        self.seed = None
        if data[2:2 + length] != xcp_key(seed, resource, self.secret):
            self.connected = False  # Part 2 §1.6.1.8: a wrong key ends the session
            self._reset()
            raise XcpRefused(XcpErr.ERR_ACCESS_LOCKED)
        self.protection &= ~resource
        return positive(bytes([self.protection]))

    # -- memory -------------------------------------------------------------------------

    def _read(self, address: int, length: int) -> bytes:
        if length < 1 or length > self.max_cto - 1:
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        if address >= ID_ADDRESS and address + length <= ID_ADDRESS + len(self.identification):
            off = address - ID_ADDRESS
            return self.identification[off:off + length]
        return self.memory.read(address, length)

    def _set_mta(self, data: bytes) -> bytes:
        ext, address = struct.unpack_from("<BI", data, 3)
        if ext:
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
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
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        out = self._read(address, length)
        self.mta = address + length
        return positive(out)

    def _download(self, data: bytes) -> bytes:
        length = struct.unpack_from("<B", data, 1)[0]
        if length < 1 or length > self.max_cto - 2 or len(data) < 2 + length:
            raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE)
        if self.protection & XcpResource.CAL_PAG:
            raise XcpRefused(XcpErr.ERR_ACCESS_LOCKED)
        self.memory.write(self.mta, data[2:2 + length])
        self.mta += length
        return positive()

    # -- dynamic DAQ --------------------------------------------------------------------
