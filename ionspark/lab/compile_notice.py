"""Saying so when numba compiles: a machine's first run spends about a minute there.

numba triggers its ``numba:compile`` event only when a kernel is not in its
on-disk cache (a cache load is silent), so the notice appears exactly when the
wait is compilation, and never on the runs after it.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

NOTICE = ("ionspark: compiling the numba kernels, first run only (about a minute; "
          "cached for the runs after it) ...")


class CompileNotice:
    """A context: one line on ``stream`` when the first kernel starts compiling,
    and how long compiling took when the context ends."""

    def __init__(self, stream: TextIO | None = None, enabled: bool = True):
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.started_at: float | None = None  # monotonic time of the first compilation
        self.ended_at: float | None = None  # ... and of the last one's end
        self.compilations = 0
        self._lock = threading.Lock()
        self._listener = None

    def __enter__(self) -> CompileNotice:
        if not self.enabled:
            return self
        from numba.core import event

        notice = self

        class _Listener(event.Listener):
            def on_start(self, ev) -> None:
                notice._compiling()

            def on_end(self, ev) -> None:
                notice.ended_at = time.monotonic()

        self._listener = _Listener()
        event.register("numba:compile", self._listener)
        return self

    def _compiling(self) -> None:
        with self._lock:  # node threads may compile at once
            self.compilations += 1
            if self.started_at is not None:
                return
            self.started_at = time.monotonic()
        print(NOTICE, file=self.stream, flush=True)

    def __exit__(self, *exc) -> None:
        if self._listener is None:
            return
        from numba.core import event

        event.unregister("numba:compile", self._listener)
        self._listener = None
        if self.started_at is not None and self.ended_at is not None and exc[0] is None:
            print(f"ionspark: numba kernels compiled in {self.ended_at - self.started_at:.0f} s "
                  f"({self.compilations} compilations)", file=self.stream, flush=True)
