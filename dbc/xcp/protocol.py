"""XCP protocol-layer codes and packet layouts, as ASAM MCD-1 XCP 1.x (Part 2, Protocol
Layer Specification) gives them.

Every packet starts with its PID byte: a command (CTO, master to slave) with its
command code (Part 2 §1.1.2 "CTO packets"), a response with 0xFF, an error with 0xFE
followed by the error code (§1.1.3 "Error handling"), a DAQ DTO with the ODT's
absolute PID (§1.1.4 "DTO packets", identification field type "absolute ODT number").
Multi-byte fields are in the slave's byte order, Intel (little-endian) here.
"""

from __future__ import annotations

import struct
from enum import IntEnum

#: Protocol-layer and transport-layer versions reported by CONNECT (XCP 1.x).
XCP_PROTOCOL_VERSION = 1
XCP_TRANSPORT_VERSION = 1
#: The PID of a positive response, of an error packet and of an event packet (§1.1.3).
PID_RES = 0xFF
PID_ERR = 0xFE
PID_EV = 0xFD


class XcpCmd(IntEnum):
    """Command codes of the commands this slave knows (Part 2 §1.6, "Table of command
    codes")."""

    CONNECT = 0xFF
    DISCONNECT = 0xFE
    GET_STATUS = 0xFD
    SYNCH = 0xFC
    GET_COMM_MODE_INFO = 0xFB
    GET_ID = 0xFA
    GET_SEED = 0xF8
    UNLOCK = 0xF7
    SET_MTA = 0xF6
    UPLOAD = 0xF5
    SHORT_UPLOAD = 0xF4
    DOWNLOAD = 0xF0
    SET_DAQ_PTR = 0xE2
    WRITE_DAQ = 0xE1
    SET_DAQ_LIST_MODE = 0xE0
    START_STOP_DAQ_LIST = 0xDE
    START_STOP_SYNCH = 0xDD
    GET_DAQ_PROCESSOR_INFO = 0xDA
    GET_DAQ_RESOLUTION_INFO = 0xD9
    FREE_DAQ = 0xD6
    ALLOC_DAQ = 0xD5
    ALLOC_ODT = 0xD4
    ALLOC_ODT_ENTRY = 0xD3


class XcpErr(IntEnum):
    """Error codes of an ERR packet (Part 2 §1.7.3, "Error codes")."""

    ERR_CMD_SYNCH = 0x00
    ERR_CMD_BUSY = 0x10
    ERR_DAQ_ACTIVE = 0x11
    ERR_CMD_UNKNOWN = 0x20
    ERR_CMD_SYNTAX = 0x21
    ERR_OUT_OF_RANGE = 0x22
    ERR_WRITE_PROTECTED = 0x23
    ERR_ACCESS_DENIED = 0x24
    ERR_ACCESS_LOCKED = 0x25
    ERR_MODE_NOT_VALID = 0x27
    ERR_SEQUENCE = 0x29
    ERR_DAQ_CONFIG = 0x2A
    ERR_MEMORY_OVERFLOW = 0x30
    ERR_GENERIC = 0x31


class XcpResource(IntEnum):
    """Resource bits of CONNECT, GET_STATUS, GET_SEED and UNLOCK (Part 2 §1.6.1.1
    "CONNECT", RESOURCE parameter)."""

    CAL_PAG = 0x01
    DAQ = 0x04
    STIM = 0x08
    PGM = 0x10


#: SESSION_STATUS bit of GET_STATUS: at least one DAQ list is running (§1.6.1.3).
SESSION_DAQ_RUNNING = 0x40
#: DAQ_PROPERTIES of GET_DAQ_PROCESSOR_INFO: DAQ_CONFIG_TYPE dynamic | PRESCALER_SUPPORTED
#: (Part 2 §1.6.4.6 "GET_DAQ_PROCESSOR_INFO").
DAQ_PROPERTIES_DYNAMIC_PRESCALER = 0x03
#: DAQ_KEY_BYTE: optimisation default, address extension free, identification field
#: "absolute ODT number" (§1.6.4.6).
DAQ_KEY_ABSOLUTE_PID = 0x00
#: WRITE_DAQ's BIT_OFFSET for "not a bit" (§1.6.4.3 "WRITE_DAQ").
NO_BIT_OFFSET = 0xFF


class XcpRefused(Exception):
    """A command the slave refuses, with the error code its ERR packet carries."""

    def __init__(self, code: XcpErr, why: str = ""):
        super().__init__(why or code.name)
        self.code = code


def positive(payload: bytes = b"") -> bytes:
    """A positive response: PID 0xFF then the command's response parameters."""
    return bytes([PID_RES]) + payload


def error(code: XcpErr) -> bytes:
    """An ERR packet: PID 0xFE then the error code (§1.1.3)."""
    return bytes([PID_ERR, int(code)])


def connect_response(resource: int, max_cto: int, max_dto: int) -> bytes:
    """CONNECT's positive response (§1.6.1.1): RESOURCE, COMM_MODE_BASIC (byte order
    Intel, address granularity byte, OPTIONAL: GET_COMM_MODE_INFO answers), MAX_CTO,
    MAX_DTO (WORD), protocol-layer and transport-layer versions."""
    comm_mode_basic = 0x80  # OPTIONAL; BYTE_ORDER 0 = Intel; ADDRESS_GRANULARITY 0 = BYTE
    return positive(struct.pack("<BBBHBB", resource, comm_mode_basic, max_cto, max_dto,
                                XCP_PROTOCOL_VERSION, XCP_TRANSPORT_VERSION))


def status_response(session_status: int, protection: int) -> bytes:
    """GET_STATUS's positive response (§1.6.1.3): SESSION_STATUS, the current resource
    protection status, STATE_NUMBER (0), SESSION_CONFIGURATION_ID (WORD, 0)."""
    return positive(struct.pack("<BBBH", session_status, protection, 0, 0))


def comm_mode_info_response(queue_size: int = 0) -> bytes:
    """GET_COMM_MODE_INFO's positive response (§1.6.1.4): no optional mode (neither
    master block mode nor interleaved), MAX_BS, MIN_ST, QUEUE_SIZE, driver version."""
    return positive(struct.pack("<BBBBBBB", 0, 0, 0, 0, 0, queue_size, 0x10))


def daq_processor_info_response(max_daq: int, max_event: int) -> bytes:
    """GET_DAQ_PROCESSOR_INFO's positive response (§1.6.4.6): DAQ_PROPERTIES, MAX_DAQ
    (WORD), MAX_EVENT_CHANNEL (WORD), MIN_DAQ (0: no predefined lists), DAQ_KEY_BYTE."""
    return positive(struct.pack("<BHHBB", DAQ_PROPERTIES_DYNAMIC_PRESCALER, max_daq,
                                max_event, 0, DAQ_KEY_ABSOLUTE_PID))


def daq_resolution_info_response(max_entry: int) -> bytes:
    """GET_DAQ_RESOLUTION_INFO's positive response (§1.6.4.7): ODT entries of byte
    granularity up to ``max_entry`` bytes for DAQ, none for STIM, TIMESTAMP_MODE 0 (no
    timestamps), TIMESTAMP_TICKS 0."""
    return positive(struct.pack("<BBBBBH", 1, max_entry, 1, 0, 0, 0))
