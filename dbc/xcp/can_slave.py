"""XCP on CAN (ASAM MCD-1 XCP Part 3, "Transport Layer Specification XCP on CAN"): one
CAN ID master -> slave carries the commands, one slave -> master the responses, errors
and DAQ DTOs, one XCP packet per frame, no header or tail. On a classic bus a frame is
at most 8 bytes (MAX_CTO = MAX_DTO = 8); on CAN FD (MAX_DLC 64) the packet is padded to
the next valid FD length. The IDs are reserved in dbc/ionspark.dbc's comments and in
docs/xcp.md (:data:`XCP_CAN_IDS`).
"""

from __future__ import annotations

import can
from can.util import dlc2len, len2dlc

from dbc.xcp.slave import XcpSlave

#: The XCP CAN IDs of each slave, (master -> slave, slave -> master), standard 11-bit:
#: below the OBD diagnostic range, above every message of the contract (the
#: heartbeats, 0x701-0x705, keep the higher priority).
XCP_CAN_IDS = {"ecu": (0x740, 0x741), "host": (0x742, 0x743)}


def xcp_packet_limits(fd: bool) -> tuple[int, int]:
    """(MAX_CTO, MAX_DTO) on a classic (8, 8) or an FD (64, 64) bus."""
    return (64, 64) if fd else (8, 8)


class XcpCanSlave:
    """A slave on its two CAN IDs: :meth:`on_frame` answers the commands addressed to
    it (and ignores every other frame), :meth:`on_event` frames the DTOs of an event."""

    def __init__(self, slave: XcpSlave, cmd_id: int, res_id: int, fd: bool = False):
        if (slave.max_cto, slave.max_dto) != xcp_packet_limits(fd):
            raise ValueError(f"an {'FD' if fd else 'classic'} bus carries packets of "
                             f"{xcp_packet_limits(fd)} bytes, the slave has "
                             f"{(slave.max_cto, slave.max_dto)}")
        self.slave, self.cmd_id, self.res_id, self.fd = slave, cmd_id, res_id, fd
        self.commands = 0
        self.dtos = 0

    def can_filters(self) -> list[dict]:
        """python-can filters passing this slave's command frames only."""
        return [{"can_id": self.cmd_id, "can_mask": 0x7FF, "extended": False}]

    def _frame(self, packet: bytes) -> can.Message:
        if self.fd:
            size = dlc2len(len2dlc(len(packet)))  # the next length an FD frame can have
            packet = packet + bytes(size - len(packet))
        return can.Message(arbitration_id=self.res_id, is_extended_id=False, data=packet,
                           is_fd=self.fd, bitrate_switch=self.fd)

    def on_frame(self, msg: can.Message, now: float) -> list[can.Message]:
        """The response to a command frame; nothing for any other frame."""
        if (msg.arbitration_id != self.cmd_id or msg.is_extended_id or msg.is_error_frame
                or msg.is_remote_frame):
            return []
        self.commands += 1
        response = self.slave.on_command(bytes(msg.data))
        return [self._frame(response)] if response else []

    def on_event(self, channel: int, now: float) -> list[can.Message]:
        """The DTO frames event channel ``channel`` produces at ``now``."""
        frames = [self._frame(dto) for dto in self.slave.on_event(channel, now)]
        self.dtos += len(frames)
        return frames
