"""slcan reception at the serial line's pace: python-can's ``slcanBus`` reading what the
port holds in one call instead of one byte at a time.

python-can 4.6's ``slcanBus._read`` asks pyserial for each byte separately
(``serial.read(1)``: a ``select`` and a ``read`` system call per byte, some 14 µs a byte
on a PC), so a node on an slcan adapter parses at most ~3,000 8-byte frames/s, which an
slcan adapter sends for every frame on the bus (it has no hardware filter): the host
could not follow one classic cylinder past ~5,000 rpm (``docs/hil.md``).
:class:`SlcanRxBus` reads everything the port has waiting at once, splits it into
lines at each CR or BEL, and hands python-can's parser one line at a time through the
queue python-can's ``_recv_internal`` already reads first. Commands, bit rates, FD and
the frames themselves are python-can's.
"""

from __future__ import annotations

import re

from can.interfaces.slcan import serial, slcanBus

_LINE = re.compile(rb"[^\r\x07]*[\r\x07]")  # CR ends a line, BEL is an error answer


class SlcanRxBus(slcanBus):
    """python-can's ``slcanBus`` with a chunked reader (see the module's text)."""

    def _read(self, timeout: float | None) -> str | None:
        deadline = serial.Timeout(timeout)
        port, buf = self.serialPortOrig, self._buffer
        while True:
            chunk = port.read(max(1, port.in_waiting))  # waits up to the port's timeout
            if chunk:
                buf.extend(chunk)
                lines = _LINE.findall(buf)
                if lines:
                    del buf[:sum(map(len, lines))]
                    for line in lines[1:]:
                        self._queue.put(line.decode())
                    return lines[0].decode()
            if deadline.expired():
                return None
