"""Fault counters: every reason a received frame or buffer was rejected, counted.

One :class:`FaultCounters` per node goes into its summary.json
(``faults.as_dict()``). The checker (:mod:`dbc.e2e`) and the buffer assembler
(:mod:`dbc.buffers`) share the same object and the same reason names.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping

#: Rejection reasons of :class:`dbc.e2e.Checker`.
FRAME_REASONS: tuple[str, ...] = (
    "bad_crc",  # E2E CRC does not match data + Data ID
    "repeated_counter",  # alive counter equal to the last accepted one
    "stale_counter",  # alive counter jumped by more than E2EMaxDeltaCounter
    "unexpected_cycle",  # cycle number is not the one the caller expects
    "unknown_id",  # arbitration ID not in the DBC (for this bus variant)
    "bad_length",  # data length differs from the DBC's DLC
    "decode_error",  # cantools could not decode the payload
    "implausible",  # a cylinder the run does not have, or a cycle outside the window
)
#: Rejection reasons of :class:`dbc.buffers.BufferAssembler`.
BUFFER_REASONS: tuple[str, ...] = (
    "incomplete_buffer",  # a newer cycle (or flush) arrived before all segments
    "duplicate_segment",  # the same segment twice for one cycle: buffer dropped
    "out_of_range",  # segment index (or a value) outside what the DBC defines
    "bad_buffer_crc",  # the segments do not reproduce the buffer's CRC-32
)
REASONS: tuple[str, ...] = FRAME_REASONS + BUFFER_REASONS


class FaultCounters(Mapping[str, int]):
    """Dict-like ``reason -> count``; every reason in :data:`REASONS` is present (0 if unseen).

    >>> f = FaultCounters(); f.count("bad_crc", "EcuSpark"); f["bad_crc"], f.total
    (1, 1)
    """

    def __init__(self) -> None:
        self._counts: dict[str, int] = dict.fromkeys(REASONS, 0)
        self._by_message: dict[str, dict[str, int]] = {}

    def count(self, reason: str, message: str | None = None, n: int = 1) -> None:
        """Add ``n`` to ``reason`` (and to its per-message tally when ``message`` is given)."""
        if reason not in self._counts:
            raise ValueError(f"unknown fault reason {reason!r}; expected one of {REASONS}")
        self._counts[reason] += n
        if message is not None:
            per = self._by_message.setdefault(message, {})
            per[reason] = per.get(reason, 0) + n

    def __getitem__(self, reason: str) -> int:
        return self._counts[reason]

    def __iter__(self) -> Iterator[str]:
        return iter(self._counts)

    def __len__(self) -> int:
        return len(self._counts)

    @property
    def total(self) -> int:
        """Sum over all reasons."""
        return sum(self._counts.values())

    def by_message(self) -> dict[str, dict[str, int]]:
        """``message name -> {reason: count}`` for the reasons seen on each message."""
        return {name: dict(per) for name, per in self._by_message.items()}

    def as_dict(self) -> dict[str, object]:
        """JSON-ready summary: ``{"total": n, "counts": {...}, "by_message": {...}}``."""
        return {"total": self.total, "counts": dict(self._counts), "by_message": self.by_message()}

    def __repr__(self) -> str:
        seen = {k: v for k, v in self._counts.items() if v}
        return f"FaultCounters({seen})"
