"""XCP on CAN: a slave core (ASAM MCD-1 XCP 1.x) the ECU and the host serve their
calibration and measurement variables with.

One job per module: :mod:`dbc.xcp.protocol` (codes and packet layouts),
:mod:`dbc.xcp.memory` (the typed variables at their addresses), :mod:`dbc.xcp.seedkey`
(the bench lock), :mod:`dbc.xcp.daq` (dynamic DAQ lists and event channels),
:mod:`dbc.xcp.slave` (the state machine, pure: no bus, no clock) and
:mod:`dbc.xcp.can_slave` (CAN frames in, CAN frames out). docs/xcp.md says how a
calibration tool points at it.
"""
