"""udp_multicast reception that loses no frame unseen: python-can's ``UdpMulticastBus``
with the receive buffer of :class:`dbc.socketcan_rx.SocketcanRxBus` and the kernel's drop
count.

Each CAN frame is one UDP datagram; a process that does not read for a while has the
kernel drop what its socket's queue (``net.core.rmem_default``, 212,992 bytes: a few
hundred datagrams) cannot hold, silently. A lockstep run on classic CAN sends 72 frames
per cycle as fast as the nodes answer: measured, the recorder then lost a frame in one
run of two at the default size. :class:`UdpMulticastRxBus` asks for ``receive_buffer_bytes``
and counts what the kernel still drops (``SO_MEMINFO``, Linux): :attr:`kernel_drops`,
:attr:`rcvbuf_bytes`, as on SocketCAN. A queued datagram costs about what a CAN frame
does (measured on loopback, Linux 6.x: 832 bytes for a classic frame, 1,280 for a 64-byte
FD frame, against 768), so the SocketCAN nodes' buffer holds about as long a stall.
Elsewhere (macOS, Windows) the buffer is asked for with ``SO_RCVBUF`` and the drops are
not known (None).
"""

from __future__ import annotations

import contextlib
import socket

from can.interfaces.udp_multicast import UdpMulticastBus

from .socketcan_rx import size_receive_buffer, socket_drops


class UdpMulticastRxBus(UdpMulticastBus):
    """python-can's ``UdpMulticastBus``, its socket's receive buffer sized
    (``receive_buffer_bytes``; None leaves the kernel's default) and its drops counted."""

    def __init__(self, channel: str = UdpMulticastBus.DEFAULT_GROUP_IPv6, *args,
                 receive_buffer_bytes: int | None = None, **kwargs) -> None:
        super().__init__(channel, *args, **kwargs)
        self.channel = channel  # the group, as SocketcanBus.channel names its interface
        self.rcvbuf_wanted = receive_buffer_bytes
        self._sock = getattr(self._multicast, "_socket", None)
        self._drops: int | None = None
        self.rcvbuf_bytes: int | None = None
        if self._sock is None:  # a python-can whose insides differ: its default, unknown
            return
        if receive_buffer_bytes is not None:
            with contextlib.suppress(OSError):
                size_receive_buffer(self._sock, receive_buffer_bytes)
        self.rcvbuf_bytes = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)

    @property
    def rmem_max_needed(self) -> int | None:
        """The ``net.core.rmem_max`` that grants :attr:`rcvbuf_wanted` (the kernel doubles
        what it grants), or None."""
        return None if self.rcvbuf_wanted is None else -(-self.rcvbuf_wanted // 2)

    @property
    def kernel_drops(self) -> int | None:
        """Datagrams the kernel dropped because this socket's queue was full, so far (the
        final count once the bus is shut down); None where the kernel does not say."""
        if self._sock is not None and self._sock.fileno() != -1:
            drops = socket_drops(self._sock)
            if drops is not None:
                self._drops = max(self._drops or 0, drops)
        return self._drops

    def shutdown(self) -> None:
        self.kernel_drops  # noqa: B018 - the last word before the socket closes
        super().shutdown()
