"""ionspark's CAN contract: ``ionspark.dbc`` and the code that speaks it.

The DBC is the single source of every ID, layout, scaling and unit; this
package only reads it. One module per job:

=================  =============================================================
``contract``       :func:`load_database` (cantools db of one bus variant),
                   :func:`load_contract` (which message is which buffer, E2E
                   Data IDs, heartbeats, sample angles)
``e2e``            :class:`Encoder` (physical dict -> ``can.Message``, counter
                   and CRC filled), :class:`Checker` (one per node: decode,
                   check CRC/counter/cycle, count faults), :func:`crc8_sae_j1850`
``buffers``        :func:`segment_buffer`, :class:`BufferAssembler`,
                   :func:`counts_to_physical`, :func:`physical_to_counts`
``fastpath``       numpy pack/unpack of the 12-bit sample frames (bit-exact with
                   cantools, used by ``buffers``)
``faults``         :class:`FaultCounters` (dict-like, every reason counted)
``plausibility``   :class:`~dbc.plausibility.CycleWindow` (the run's cylinders and the
                   engine's present cycle: what a frame must be about to be believed)
``busload``        :func:`bus_load`, :func:`busload_report`
``fuzz``           :class:`~dbc.fuzz.FrameFuzzer`, :func:`~dbc.fuzz.run_fuzzer` (seeded
                   random traffic for a live bus: a fault campaign)
=================  =============================================================

Typical node edge::

    faults, window = FaultCounters(), CycleWindow(cylinders=(1, 3, 4, 2))
    rx = Checker("Host", faults=faults, window=window)
    asm, enc = BufferAssembler(faults, window=window), Encoder()
    for msg in bus:
        if asm.accepts(msg):
            if (buf := asm.feed(msg)) is not None:
                ppp = estimate(buf.angles, buf.physical())   # µA, deg ATDC
        elif (r := rx.check(msg)) is not None and r.ok:
            ...
    bus.send(enc.encode("HostCorrection", {...}))

``classic=True`` everywhere selects the 8-byte buffer variant (32 segments of 4
samples, low byte of the cycle) for adapters without CAN FD; the default is CAN
FD with BRS (4 segments of 32 samples).
"""

from .buffers import (
    Buffer,
    BufferAssembler,
    counts_to_physical,
    extend_cycle,
    extend_from_cycle,
    extend_next_cycle,
    physical_to_counts,
    segment_buffer,
)
from .busload import bus_load, busload_report, classic_frame_bits, fd_frame_bits
from .contract import DBC_PATH, BufferSpec, Contract, E2ESpec, load_contract, load_database
from .e2e import Checker, Encoder, Rx, crc8_sae_j1850, e2e_crc
from .faults import BUFFER_REASONS, FRAME_REASONS, REASONS, FaultCounters

__all__ = [
    "BUFFER_REASONS",
    "DBC_PATH",
    "FRAME_REASONS",
    "REASONS",
    "Buffer",
    "BufferAssembler",
    "BufferSpec",
    "Checker",
    "Contract",
    "E2ESpec",
    "Encoder",
    "FaultCounters",
    "Rx",
    "bus_load",
    "busload_report",
    "classic_frame_bits",
    "counts_to_physical",
    "crc8_sae_j1850",
    "e2e_crc",
    "extend_cycle",
    "extend_from_cycle",
    "extend_next_cycle",
    "fd_frame_bits",
    "load_contract",
    "load_database",
    "physical_to_counts",
    "segment_buffer",
]
