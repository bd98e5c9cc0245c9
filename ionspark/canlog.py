"""CAN logs in the formats the test-bench tools read, through python-can's writers and readers.

The format follows the file's suffix, as ``can.Logger`` and ``can.LogReader`` pick
it. A log is written to ``NAME.partial`` and renamed into place only when it is
closed whole: a run that died leaves a file marked partial, never one that passes
for a complete log.

The channel a log names is the run's (``vcan0``, ``can0``) so that can-utils'
``canplayer`` replays a candump log as is; the in-process virtual bus's own name
(``ionspark-1a2b3c4d``) is never written. Vector's formats number their
channels: a name that is not a number is channel 1 there.
"""

from __future__ import annotations

import copy
import importlib
import sys
from collections.abc import Iterator
from pathlib import Path


def import_can():
    """``import can``, without its MF4 support when nothing imported python-can yet.

    ``can.io`` imports asammdf (and with it pandas, sympy, canmatrix...) for
    its MF4 reader and writer whenever asammdf is installed: measured 1.2-1.9 s
    of every ionspark process's start on a PC and 40 s in the emulated vcan
    guest, five times per run in processes. Only an MF4 log needs it, so
    asammdf is hidden while python-can imports and is importable again
    afterwards; :func:`_mf4_module` loads python-can's MF4 support when a log
    asks for it.
    """
    if "can" in sys.modules or "asammdf" in sys.modules:
        import can
    else:
        sys.modules["asammdf"] = None  # type: ignore[assignment] - ImportError on import
        try:
            import can
        finally:
            if sys.modules.get("asammdf", 0) is None:
                del sys.modules["asammdf"]
    return can


can = import_can()

#: Log formats by suffix: what reads them.
LOG_FORMATS = {
    ".log": "candump -L text: can-utils (canplayer, log2asc), cantools decode",
    ".asc": "Vector ASCII: CANalyzer, CANoe",
    ".blf": "Vector binary logging format: CANalyzer, CANoe",
    ".mf4": "ASAM MDF 4 bus logging: CANape, INCA, asammdf",
}
#: ... and the formats only read (python-can's TRC writer drops CAN FD frames, its CSV
#: keeps no FD flag: ``ionspark replay`` restores it from the length).
READ_FORMATS = {**LOG_FORMATS, ".trc": "PEAK trace: PCAN-View, PCAN-Explorer",
                ".csv": "python-can's CSV"}


def check_log_name(name: str) -> str | None:
    """Why ``name`` cannot be a log of this project (None: it can)."""
    suffix = Path(name).suffix.lower()
    if suffix not in LOG_FORMATS:
        return (f"{name}: the log format follows the suffix, one of "
                f"{', '.join(LOG_FORMATS)} (not {suffix or 'none'!r})")
    return None


def _mf4_module():
    """python-can's MF4 module, usable: :func:`import_can` imported python-can with
    asammdf hidden, which leaves the module without it until it is loaded again."""
    import can.io.mf4 as mf4

    if mf4.asammdf is None:
        try:
            import asammdf  # noqa: F401
        except ImportError:
            raise ValueError("MF4 logs need asammdf: pip install 'ionspark[mdf]'") from None
        mf4 = importlib.reload(mf4)
    return mf4


def _writer(path: Path, suffix: str, channel: str):
    if suffix == ".mf4":
        return _mf4_module().MF4Writer(path)
    if suffix == ".log":
        return can.CanutilsLogWriter(path, channel=channel)
    return {".asc": can.ASCWriter, ".blf": can.BLFWriter}[suffix](
        path, channel=channel_number(channel))


def channel_number(channel: str) -> int:
    """The channel number of the formats that number them (ASC, BLF, MF4): the
    name's if it is a number ("2"), else 1."""
    return int(channel) if channel.isdigit() and 0 < int(channel) < 256 else 1


class LogFile:
    """One log being written: ``write`` every frame, ``close`` renames it into place."""

    def __init__(self, path: str | Path, channel: str = "vcan0"):
        self.path = Path(path)
        self.suffix = self.path.suffix.lower()
        problem = check_log_name(self.path.name)
        if problem:
            raise ValueError(problem)
        self.channel = channel
        self.partial = self.path.with_name(self.path.name + ".partial")
        self._writer = _writer(self.partial, self.suffix, channel)
        # Each frame goes in on the run's channel, not the bus object's: candump text
        # would name the in-process bus, and the numbered formats would take the
        # digits of its name for a channel number (MF4: "out of bounds for uint8").
        # A frame already on it is written as it is: on SocketCAN every frame of
        # can.log (a copy per frame costs the recorder ~100 us in a one-CPU guest).
        self._frame_channel: str | int = (channel if self.suffix == ".log"
                                          else channel_number(channel))
        self.frames = 0

    def write(self, msg: can.Message) -> None:
        if msg.channel != self._frame_channel:
            msg = copy.copy(msg)
            msg.channel = self._frame_channel
        self._writer.on_message_received(msg)
        self.frames += 1

    def flush(self) -> None:
        """Hand what is written so far to the OS (a text log then survives a kill
        up to its last whole line)."""
        file = getattr(self._writer, "file", None)
        if file is not None:
            file.flush()

    def close(self) -> Path:
        """Finish the file and put it in place; its path."""
        self._writer.stop()
        self.partial.replace(self.path)
        return self.path


def read_log(path: str | Path) -> Iterator[can.Message]:
    """The frames of a log in any format of :data:`READ_FORMATS` (gzip'd ``.log.gz``
    too), in file order; ``ValueError`` in one line for one that cannot be read."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".gz":
        suffix = Path(path.stem).suffix.lower()
    if suffix not in READ_FORMATS:
        raise ValueError(f"{path}: unknown log format {suffix or '(no suffix)'!r} (python-can "
                         f"reads {', '.join(READ_FORMATS)})")
    if not path.is_file():
        raise ValueError(f"{path}: no such log file")
    try:
        if suffix == ".mf4":
            reader = _mf4_module().MF4Reader(path)
        elif suffix == ".asc":  # the times of the frames, not since the first
            reader = can.LogReader(path, relative_timestamp=False)
        else:
            reader = can.LogReader(path)
    except Exception as exc:  # noqa: BLE001 - each reader fails its own way (BLFParseError)
        raise ValueError(f"{path}: not a readable {suffix} log ({exc})") from None
    try:
        yield from reader
    except Exception as exc:  # noqa: BLE001 - a file cut or corrupt partway
        raise ValueError(f"{path}: not a readable {suffix} log ({exc})") from None
    finally:
        reader.stop()
