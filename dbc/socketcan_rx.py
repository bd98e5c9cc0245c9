"""SocketCAN reception that loses no frame unseen: a sized receive queue, counted drops.

A SocketCAN socket's receive queue is bounded by its ``SO_RCVBUF`` (the kernel's
default ``net.core.rmem_default`` is 212,992 bytes: 278 frames). When a process
does not read for a while (a loaded one-CPU machine deschedules it) the kernel
drops whatever does not fit, silently: python-can's ``recv`` only ever sees the
frames that were kept. :class:`SocketcanRxBus` is python-can's ``SocketcanBus``
with two additions:

* the receive buffer is set to ``receive_buffer_bytes`` (``SO_RCVBUFFORCE`` where
  the process may, i.e. as root; else ``SO_RCVBUF``, which the kernel caps at
  ``net.core.rmem_max``), and the size the kernel granted is read back
  (:attr:`SocketcanRxBus.rcvbuf_bytes`);
* the kernel's drop count is kept (:attr:`SocketcanRxBus.kernel_drops`): from the
  ``SO_RXQ_OVFL`` number each received frame carries, and exactly from
  ``SO_MEMINFO`` whenever it is asked for and once more when the bus shuts down.

Everything else (filters, CAN FD, error frames, ``is_rx``, timestamps, the
message itself) is python-can's: each ``recvmsg`` result goes through python-can's
own ``capture_message``.

:func:`receive_buffer_bytes` is the size for the worst burst the DBC allows, at a
given engine speed: see its docstring for the figures.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import time

import can
from can.interfaces.socketcan import constants
from can.interfaces.socketcan.socketcan import SocketcanBus, capture_message

from .busload import bus_load
from .contract import load_contract

# Linux socket options the socket module does not name (asm-generic/socket.h).
SO_RCVBUFFORCE = 33  # SO_RCVBUF beyond net.core.rmem_max; needs CAP_NET_ADMIN
SO_RXQ_OVFL = 40  # each received skb carries the socket's drop count (a uint32 cmsg)
SO_MEMINFO = 55  # u32[SK_MEMINFO_VARS]: queue memory, buffer sizes, drops
SK_MEMINFO_RCVBUF = 1
SK_MEMINFO_DROPS = 8  # sk_drops, the counter SO_RXQ_OVFL reports (Linux >= 4.15)

#: The kernel's memory charge (skb truesize) per queued CAN frame, measured on
#: Linux 6.1 (user-mode Linux 6.1.176 and Debian's 6.1.0 under QEMU): classic and
#: CAN FD frames alike take 768 bytes (``SO_MEMINFO`` after one queued frame; and
#: 131 frames fit into a 100,000-byte SO_RCVBUF: ceil(100000 / 768) = 131, the
#: queue accepts a frame while what it holds is below the limit).
SKB_TRUESIZE = 768
#: How long a node may go without reading its socket, and lose nothing: a loaded
#: one-CPU machine (the CI guest) can leave a runnable process waiting for its
#: turn, a garbage collection or the others' numba work for a few hundred ms.
STALL_S = 0.5

_TIMESTAMP = struct.Struct("@ll")  # struct timespec of SO_TIMESTAMPNS
_U32 = struct.Struct("@I")
#: Room for both control messages of one frame: its timestamp and its drop count.
ANCILLARY_SIZE = socket.CMSG_SPACE(_TIMESTAMP.size) + socket.CMSG_SPACE(_U32.size)
_MEMINFO_SIZE = 4 * (SK_MEMINFO_DROPS + 1)


def burst_frames_per_s(rpm: float) -> float:
    """Frames per second of the busiest schedule the DBC can carry at ``rpm``: as
    many cylinders as its ``Cylinder`` signals can number, on classic CAN (a
    buffer is 32 frames there, 4 on CAN FD), from :func:`dbc.busload.bus_load`."""
    contract = load_contract(True)
    cylinder = contract.message("EngineState").get_signal_by_name("Cylinder")
    return bus_load(rpm, int(cylinder.maximum), classic=True)["frames_per_s"]


def receive_buffer_bytes(rpm: float, stall_s: float = STALL_S,
                         truesize: int = SKB_TRUESIZE) -> int:
    """The receive buffer (``SO_RCVBUF`` as the kernel reports it) that holds
    ``stall_s`` of the busiest schedule at ``rpm`` (:func:`burst_frames_per_s`),
    at ``truesize`` bytes per frame. At the plant model's 7000 rpm top speed: 8
    cylinders, 33,681 frames/s, 0.5 s -> 16,841 frames -> 12,933,888 bytes."""
    return math.ceil(burst_frames_per_s(rpm) * stall_s) * truesize


def parse_ancillary(ancdata) -> tuple[tuple | None, int | None]:
    """``(the SO_TIMESTAMPNS control message, the SO_RXQ_OVFL drop count)`` of one
    ``recvmsg``; each None where absent (the kernel sends no drop count while
    the socket has dropped nothing)."""
    stamp = drops = None
    for cmsg in ancdata:
        level, kind, data = cmsg
        if level != socket.SOL_SOCKET:
            continue
        if kind == constants.SO_TIMESTAMPNS:
            stamp = cmsg
        elif kind == SO_RXQ_OVFL and len(data) >= _U32.size:
            drops = _U32.unpack_from(data)[0]
    return stamp, drops


def size_receive_buffer(sock: socket.socket, wanted: int) -> None:
    """Give ``sock`` a receive buffer of ``wanted`` bytes as the kernel reports it
    (``SO_RCVBUFFORCE`` where the process may, else ``SO_RCVBUF``, capped at
    ``net.core.rmem_max``); a buffer already larger is never shrunk."""
    if sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= wanted:
        return
    # The kernel doubles the value it is given (for its bookkeeping) and
    # reports the doubled figure; queued frames are charged at their truesize
    # against that doubled figure, so half of it is asked for.
    half = min(-(-wanted // 2), 2**31 - 1)
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, half)
    except PermissionError:  # no CAP_NET_ADMIN: capped at net.core.rmem_max
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, half)


def socket_drops(sock: socket.socket) -> int | None:
    """What the kernel dropped from ``sock``'s full receive queue so far (any socket
    type: ``SO_MEMINFO``'s ``sk_drops``); None where the kernel does not say (not
    Linux, or older than 4.15)."""
    try:
        info = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, _MEMINFO_SIZE)
    except OSError:
        return None
    if len(info) < _MEMINFO_SIZE:  # older than SK_MEMINFO_DROPS
        return None
    return struct.unpack_from("@I", info, 4 * SK_MEMINFO_DROPS)[0]


class _Received:
    """One ``recvmsg`` result, given to python-can's ``capture_message`` in place of
    the socket, so that python-can builds the message (IDs, flags, FD, error and
    remote frames, ``is_rx``, channel) exactly as it does for its own bus."""

    __slots__ = ("result",)

    def __init__(self, result: tuple) -> None:
        self.result = result

    def recvmsg(self, *_args) -> tuple:
        return self.result


class SocketcanRxBus(SocketcanBus):
    """python-can's ``SocketcanBus`` with a sized receive buffer and the kernel's
    drop count (see the module docstring). ``receive_buffer_bytes`` None leaves
    the kernel's default; a buffer already larger is never shrunk."""

    def __init__(self, channel: str = "", *args, receive_buffer_bytes: int | None = None,
                 **kwargs) -> None:
        super().__init__(channel, *args, **kwargs)
        self.rcvbuf_wanted = receive_buffer_bytes
        self._drops_seen = 0  # the latest SO_RXQ_OVFL count
        self._drops = 0  # the latest known count, from either source
        self.socket.setsockopt(socket.SOL_SOCKET, SO_RXQ_OVFL, 1)
        if receive_buffer_bytes is not None:
            self._size_receive_buffer(receive_buffer_bytes)
        self.rcvbuf_bytes = self.socket.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    def _size_receive_buffer(self, wanted: int) -> None:
        size_receive_buffer(self.socket, wanted)

    @property
    def rmem_max_needed(self) -> int | None:
        """The ``net.core.rmem_max`` that lets an unprivileged process have
        :attr:`rcvbuf_wanted` (the kernel doubles what it grants), or None."""
        return None if self.rcvbuf_wanted is None else -(-self.rcvbuf_wanted // 2)

    @property
    def kernel_drops(self) -> int:
        """Frames the kernel dropped because this socket's queue was full, so far
        (the final count once the bus is shut down)."""
        if self.socket.fileno() != -1:
            self._drops = max(self._drops, self._meminfo_drops())
        return self._drops

    @property
    def drops_seen(self) -> int:
        """The drop count the last received frame carried (``SO_RXQ_OVFL``): it
        lags :attr:`kernel_drops` by the drops after that frame was queued."""
        return self._drops_seen

    def _meminfo_drops(self) -> int:
        drops = socket_drops(self.socket)
        return self._drops_seen if drops is None else drops  # else: what the frames said

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            ready, _, _ = select.select([self.socket], [], [], timeout)
        except OSError as error:  # the interface went down, ...
            raise can.CanOperationError(f"Failed to receive: {error.strerror}",
                                        error.errno) from error
        if not ready:
            return None, self._is_filtered
        try:
            frame, ancdata, flags, addr = self.socket.recvmsg(constants.CANFD_MTU,
                                                              ANCILLARY_SIZE)
        except OSError as error:
            raise can.CanOperationError(f"Error receiving: {error.strerror}",
                                        error.errno) from error
        stamp, drops = parse_ancillary(ancdata)
        if drops is not None:
            self._drops_seen = drops
            self._drops = max(self._drops, drops)
        if stamp is None:  # never seen (SO_TIMESTAMPNS is always on): stamp it now
            ns = time.time_ns()
            stamp = (socket.SOL_SOCKET, constants.SO_TIMESTAMPNS,
                     _TIMESTAMP.pack(ns // 10**9, ns % 10**9))
        get_channel = self.channel == ""
        msg = capture_message(_Received((frame, [stamp], flags, addr)), get_channel)
        if msg is not None and not msg.channel and self.channel:
            msg.channel = self.channel  # as python-can's own _recv_internal does
        return msg, self._is_filtered

    def shutdown(self) -> None:
        if self.socket.fileno() != -1:
            self._drops = max(self._drops, self._meminfo_drops())  # the last word
        super().shutdown()
