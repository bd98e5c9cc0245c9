"""The slave's memory map: typed variables at addresses, each read and written through
its getter and setter, so the map is a view of the node's state, not a copy of it.

A variable is a calibration (CHARACTERISTIC in the A2L: written by DOWNLOAD, inside
[minimum, maximum]) or a measurement (MEASUREMENT: read by UPLOAD and DAQ, write
protected). Byte order is Intel (little-endian), as CONNECT and the A2L's BYTE_ORDER
MSB_LAST declare; address granularity is the byte (ASAM MCD-1 XCP Part 2 §1.6.1.1).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from dbc.xcp.protocol import XcpErr, XcpRefused

#: ASAP2 data types and their little-endian struct codes.
XCP_TYPES = {"UBYTE": "<B", "UWORD": "<H", "SWORD": "<h", "ULONG": "<I",
             "FLOAT32_IEEE": "<f"}
_FLOAT32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]


@dataclass(frozen=True)
class XcpVariable:
    """One variable: its name (the A2L name), address, ASAP2 type, unit, limits, kind
    (``calibration`` or ``measurement``), description, and how to read and write it."""

    name: str
    address: int
    dtype: str
    unit: str
    minimum: float
    maximum: float
    kind: str
    getter: Callable[[], float]
    setter: Callable[[float], None] | None = None
    description: str = ""

    @property
    def size(self) -> int:
        return struct.calcsize(XCP_TYPES[self.dtype])

    def encode(self) -> bytes:
        """The getter's value in the variable's type: an integer type saturates (NaN
        reads 0), a float beyond float32 reads as infinity; a measurement the node
        cannot represent never stops a DAQ list."""
        value = float(self.getter())
        if self.dtype == "FLOAT32_IEEE":
            if math.isfinite(value) and abs(value) > _FLOAT32_MAX:
                value = math.copysign(math.inf, value)
            return struct.pack("<f", value)
        bits = 8 * self.size
        lo, hi = ((-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if self.dtype == "SWORD"
                  else (0, (1 << bits) - 1))
        number = 0 if math.isnan(value) else int(round(min(max(value, lo), hi)))
        return struct.pack(XCP_TYPES[self.dtype], number)

    def decode(self, raw: bytes) -> float:
        return struct.unpack(XCP_TYPES[self.dtype], raw)[0]


class XcpMemoryMap:
    """Variables at non-overlapping addresses; reads and writes of byte ranges."""

    def __init__(self, variables: Iterable[XcpVariable]):
        self.variables = sorted(variables, key=lambda v: v.address)
        for v in self.variables:
            if v.dtype not in XCP_TYPES:
                raise ValueError(f"{v.name}: type {v.dtype!r} is not one of {sorted(XCP_TYPES)}")
            if v.kind not in ("calibration", "measurement"):
                raise ValueError(f"{v.name}: kind {v.kind!r}")
            if v.kind == "calibration" and v.setter is None:
                raise ValueError(f"{v.name}: a calibration needs a setter")
        for a, b in zip(self.variables, self.variables[1:], strict=False):
            if a.address + a.size > b.address:
                raise ValueError(f"{a.name} and {b.name} overlap")
        names = [v.name for v in self.variables]
        if len(set(names)) != len(names):
            raise ValueError("two variables of one name")
        self.by_name = {v.name: v for v in self.variables}

    def _covering(self, address: int, length: int) -> list[XcpVariable]:
        return [v for v in self.variables
                if v.address < address + length and address < v.address + v.size]

    def read(self, address: int, length: int) -> bytes:
        """The bytes at [address, address+length): every byte must belong to a variable."""
        out = bytearray()
        covered = 0
        for v in self._covering(address, length):
            raw = v.encode()
            lo, hi = max(address, v.address), min(address + length, v.address + v.size)
            out[lo - address:hi - address] = raw[lo - v.address:hi - v.address]
            covered += hi - lo
        if covered != length:
            raise XcpRefused(XcpErr.ERR_ACCESS_DENIED,
                                 f"{length} bytes at 0x{address:08X} are not all mapped")
        return bytes(out)

    def write(self, address: int, data: bytes) -> None:
        """Write whole calibration variables, all or nothing: a range that cuts a
        variable or covers a hole is ERR_ACCESS_DENIED, a measurement
        ERR_WRITE_PROTECTED, a value outside [minimum, maximum] (or not a number)
        ERR_OUT_OF_RANGE; then nothing is written."""
        hit = self._covering(address, len(data))
        ends = [address] + [v.address + v.size for v in hit]
        if not hit or [v.address for v in hit] != ends[:-1] or ends[-1] != address + len(data):
            raise XcpRefused(XcpErr.ERR_ACCESS_DENIED,
                                 f"{len(data)} bytes at 0x{address:08X} are not whole variables")
        values = []
        for v in hit:
            if v.kind != "calibration":
                raise XcpRefused(XcpErr.ERR_WRITE_PROTECTED, f"{v.name} is a measurement")
            off = v.address - address
            value = v.decode(data[off:off + v.size])
            if not (math.isfinite(value) and v.minimum <= value <= v.maximum):
                raise XcpRefused(XcpErr.ERR_OUT_OF_RANGE,
                                     f"{v.name} = {value} outside [{v.minimum}, {v.maximum}]")
            values.append((v, value))
        for v, value in values:
            v.setter(value)
