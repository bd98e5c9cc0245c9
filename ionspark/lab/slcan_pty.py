"""An emulated slcan (Lawicel ASCII) CAN adapter on a pseudo-terminal, bridged to a
python-can bus: what python-can's ``slcan`` interface opens when no CANable is plugged in.

The pty's slave side (``/dev/pts/N``, or a symlink to it) speaks the protocol as a
CANable does: ``O``/``L``/``C`` open, listen-only, close; ``S0``-``S8`` and ``sXXYY``
bit rates (closed only); ``tIIIL..``, ``TIIIIIIIIL..``, ``rIIIL``, ``RIIIIIIIIL``
frames to send (answered ``z`` / ``Z``); ``V``, ``N``, ``F`` version, serial number and
status flags; ``Z0``/``Z1`` time stamps; ``M``/``m`` accepted (no hardware filter);
each command ends in CR, answered CR when it is done and BEL when it is not. With
``fd`` it also speaks the CAN FD extension of the CANable 2.0 firmware that python-can
4.6 uses: ``d``/``D`` (FD), ``b``/``B`` (FD with bit-rate switch) and ``Y2``/``Y5``
data bit rates. Frames from the bus reach the pty while the channel is open.

A real adapter is not infinitely fast: ``baud`` limits the serial line both ways to
baud/10 bytes/s (8N1), and ``buffer_frames`` is the adapter's queue of received frames
waiting for the line; a frame that finds it full is dropped and counted (and sets the
overrun flag that ``F`` reports), as the adapter would. With no ``baud`` the line goes
as fast as the two ends read (a USB CDC adapter such as a CANable has no baud rate).
"""

from __future__ import annotations

import collections
import contextlib
import os
import threading
import time
from pathlib import Path

from ionspark.lab.buses import can
from ionspark.lab.gateway import EchoFilter

#: Received frames an adapter holds for the serial line before it drops them.
BUFFER_FRAMES = 256
#: What ``V`` and ``N`` answer (hardware/software version, serial number).
VERSION, SERIAL_NUMBER = "1013", "IS01"
#: Data bit rates of ``Yn`` (CANable 2.0 firmware), bit/s.
DATA_BITRATES = {"1": 1_000_000, "2": 2_000_000, "4": 4_000_000, "5": 5_000_000,
                 "8": 8_000_000}
#: ``Sn``'s nominal bit rates, bit/s.
BITRATES = (10_000, 20_000, 50_000, 100_000, 125_000, 250_000, 500_000, 750_000, 1_000_000)
#: ``F``'s status bits: data overrun (a received frame lost), transmit failed.
OVERRUN, TX_FAILED = 0x08, 0x02
OK, ERROR = b"\r", b"\a"


class _Pacer:
    """A serial line of ``bytes_per_s`` (None: unlimited): :meth:`wait` returns when
    ``n`` more bytes have had time to go over it."""

    def __init__(self, bytes_per_s: float | None):
        self.bytes_per_s = bytes_per_s
        self._free_at = 0.0

    def wait(self, n: int) -> None:
        if not self.bytes_per_s:
            return
        now = time.monotonic()
        self._free_at = max(self._free_at, now) + n / self.bytes_per_s
        if self._free_at > now:
            time.sleep(self._free_at - now)


def encode_frame(msg: can.Message, timestamps: bool = False) -> bytes | None:
    """``msg`` as the line an slcan adapter sends for it (None: it has no form, e.g.
    an error frame)."""
    if msg.is_error_frame:
        return None
    ident = f"{msg.arbitration_id:08X}" if msg.is_extended_id else f"{msg.arbitration_id:03X}"
    if msg.is_fd:
        kind = "b" if msg.bitrate_switch else "d"
        dlc = f"{can.util.len2dlc(len(msg.data)):X}"
        body = bytes(msg.data) + bytes(can.util.dlc2len(int(dlc, 16)) - len(msg.data))
    elif msg.is_remote_frame:
        kind, dlc, body = "r", f"{msg.dlc}", b""
    else:
        kind, dlc, body = "t", f"{len(msg.data)}", bytes(msg.data)
    if msg.is_extended_id:
        kind = kind.upper()
    stamp = f"{int(time.monotonic() * 1000) % 60000:04X}" if timestamps else ""
    return f"{kind}{ident}{dlc}{body.hex().upper()}{stamp}\r".encode()


def decode_frame(line: str, fd: bool) -> can.Message | None:
    """The frame of an slcan transmit command (``t``, ``T``, ``r``, ``R``; ``d``, ``D``,
    ``b``, ``B`` with ``fd``), or None if it is malformed."""
    kind = line[:1]
    if kind not in "tTrRdDbB" or not kind or (kind in "dDbB" and not fd):
        return None
    extended = kind.isupper()
    width = 8 if extended else 3
    try:
        ident = int(line[1:1 + width], 16)
        dlc = int(line[1 + width], 16 if kind in "dDbB" else 10)
        payload = line[2 + width:]
        if len(line) < 2 + width or ident > (0x1FFFFFFF if extended else 0x7FF):
            return None
        if kind in "rR":
            if payload or dlc > 8:
                return None
            return can.Message(arbitration_id=ident, is_extended_id=extended,
                               is_remote_frame=True, dlc=dlc)
        size = can.util.dlc2len(dlc) if kind in "dDbB" else dlc
        if dlc > (15 if kind in "dDbB" else 8) or len(payload) != 2 * size:
            return None
        data = bytes.fromhex(payload)
    except (ValueError, IndexError):
        return None
    return can.Message(arbitration_id=ident, is_extended_id=extended, data=data,
                       is_fd=kind in "dDbB", bitrate_switch=kind in "bB")


class SlcanPty:
    """An slcan adapter on a new pty whose CAN side is ``bus`` (see the module's text).

    :attr:`path` is the pty's slave device (``link``, if given, is made a symlink to
    it); :meth:`start` starts its threads, :meth:`close` stops them and returns
    :meth:`stats`. The bus is the caller's: it is not shut down here."""

    def __init__(self, bus: can.BusABC, *, fd: bool = True, baud: int | None = None,
                 buffer_frames: int = BUFFER_FRAMES, link: str | Path | None = None):
        if not hasattr(os, "openpty"):
            raise OSError("the emulated slcan adapter needs a pseudo-terminal (Linux, macOS); "
                          "this system has none")
        import tty

        if baud is not None and baud <= 0:
            raise ValueError(f"baud must be positive, not {baud}")
        if buffer_frames < 1:
            raise ValueError(f"buffer_frames must be at least 1, not {buffer_frames}")
        self.bus, self.fd, self.baud, self.buffer_frames = bus, fd, baud, buffer_frames
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo, no line editing, no CR/LF translation
        self.path = os.ttyname(self._slave)  # kept open: the pty lives between clients
        self.link = Path(link) if link is not None else None
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            self.link.symlink_to(self.path)
        self.is_open = self.listen_only = self.timestamps = False
        self.bitrate: int | None = None
        self.data_bitrate: int | None = None
        self.flags = 0
        self.counts = collections.Counter()
        self.echo = EchoFilter()
        line = None if baud is None else baud / 10.0  # 8N1: 10 bits a byte
        self._to_host_line, self._from_host_line = _Pacer(line), _Pacer(line)
        self._out: collections.deque[tuple[bytes, bool]] = collections.deque()
        self._queued_frames = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self.error: BaseException | None = None
        self._threads = [threading.Thread(target=self._guard, args=(f,), daemon=True,
                                          name=f"slcan-{f.__name__.strip('_')}")
                         for f in (self._from_host, self._from_bus, self._to_host)]

    # ---------------------------------------------------------------- running
    def start(self) -> SlcanPty:
        for t in self._threads:
            t.start()
        return self

    def close(self) -> dict:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        os.close(self._slave)  # wakes the reader of the master (EIO) once no client is left
        for t in self._threads:
            t.join(2.0)
        with contextlib.suppress(OSError):
            os.close(self._master)
        if self.link is not None:
            with contextlib.suppress(OSError):
                self.link.unlink()
        return self.stats()

    def __enter__(self) -> SlcanPty:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict:
        """Frames each way, frames dropped (adapter queue full, FD frames on a classic
        adapter, echoes of its own), bad commands, bytes each way over the line."""
        keys = ("to_bus", "to_host", "overrun_drops", "fd_drops", "tx_errors",
                "bad_commands", "bytes_to_host", "bytes_from_host")
        return {"path": self.path, "fd": self.fd, "baud": self.baud,
                **{k: self.counts[k] for k in keys}, "echoes_dropped": self.echo.dropped}

    def _guard(self, target) -> None:
        try:
            target()
        except BaseException as exc:  # noqa: BLE001 - kept for the owner to see
            if not self._stop.is_set():
                self.error = exc
                self._stop.set()

    # ---------------------------------------------------------------- host -> adapter
    def _from_host(self) -> None:
        import select

        pending = bytearray()
        chunk = 4096 if self.baud is None else max(1, self.baud // 1000)  # ~10 ms a read
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.1)
            if not ready:
                continue
            try:
                data = os.read(self._master, chunk)
            except OSError:  # EIO: no client has the pty open (between two of them)
                time.sleep(0.05)
                continue
            self._from_host_line.wait(len(data))
            self.counts["bytes_from_host"] += len(data)
            pending += data
            while (end := pending.find(b"\r")) >= 0:
                command = pending[:end].replace(b"\n", b"").decode("ascii", "replace")
                del pending[:end + 1]
                self._reply(self._command(command))

    def _command(self, line: str) -> bytes:
        """The answer to one command line (without its CR)."""
        op, arg = line[:1], line[1:]
        if op == "":
            return OK  # python-can sends an empty line for "no data bit rate"
        if op in "tTrRdDbB":
            return self._transmit(line)
        if op in ("O", "L") and not arg and not self.is_open:
            self.is_open, self.listen_only = True, op == "L"
            return OK
        if op == "C":
            self.is_open = self.listen_only = False
            return OK
        if op == "S" and arg.isdigit() and int(arg) < len(BITRATES) and not self.is_open:
            self.bitrate = BITRATES[int(arg)]
            return OK
        if op == "s" and len(arg) == 4 and _is_hex(arg) and not self.is_open:
            self.bitrate = None  # a BTR0/BTR1 pair: some rate of its own
            return OK
        if op == "Y" and self.fd and arg in DATA_BITRATES and not self.is_open:
            self.data_bitrate = DATA_BITRATES[arg]
            return OK
        if op == "V" and not arg:
            return f"V{VERSION}\r".encode()
        if op == "N" and not arg:
            return f"N{SERIAL_NUMBER}\r".encode()
        if op == "F" and not arg:
            flags, self.flags = self.flags, 0
            return f"F{flags:02X}\r".encode()
        if op == "Z" and arg in ("0", "1") and not self.is_open:
            self.timestamps = arg == "1"
            return OK
        if op in ("M", "m") and len(arg) == 8 and _is_hex(arg):
            return OK
        self.counts["bad_commands"] += 1
        return ERROR

    def _transmit(self, line: str) -> bytes:
        msg = decode_frame(line, self.fd)
        if msg is None or not self.is_open or self.listen_only:
            self.counts["bad_commands"] += 1
            return ERROR
        self.echo.remember(msg)
        try:
            self.bus.send(msg, timeout=0.1)
        except can.CanError:
            self.counts["tx_errors"] += 1
            self.flags |= TX_FAILED
            return ERROR
        self.counts["to_bus"] += 1
        return b"Z\r" if msg.is_extended_id else b"z\r"

    # ---------------------------------------------------------------- bus -> adapter -> host
    def _from_bus(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(timeout=0.1)
            if msg is None or self.echo.is_echo(msg) or not self.is_open:
                continue
            if msg.is_fd and not self.fd:
                self.counts["fd_drops"] += 1  # a classic controller cannot take it
                continue
            line = encode_frame(msg, self.timestamps)
            if line is None:
                continue
            with self._cond:
                if self._queued_frames >= self.buffer_frames:
                    self.counts["overrun_drops"] += 1
                    self.flags |= OVERRUN
                    continue
                self._queued_frames += 1
                self._out.append((line, True))
                self._cond.notify()

    def _reply(self, answer: bytes) -> None:
        with self._cond:
            self._out.append((answer, False))
            self._cond.notify()

    def _to_host(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                while not self._out and not self._stop.is_set():
                    self._cond.wait(0.1)
                if self._stop.is_set():
                    return
                data, frame = self._out.popleft()
            self._to_host_line.wait(len(data))
            view = memoryview(data)
            while view and not self._stop.is_set():
                try:
                    view = view[os.write(self._master, view):]
                except BlockingIOError:
                    time.sleep(0.001)
            self.counts["bytes_to_host"] += len(data)
            if frame:
                self.counts["to_host"] += 1
                with self._cond:
                    self._queued_frames -= 1


def _is_hex(text: str) -> bool:
    try:
        int(text, 16)
    except ValueError:
        return False
    return True
