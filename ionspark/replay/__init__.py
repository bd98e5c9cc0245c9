"""Replaying a recorded CAN log into one node (``ionspark replay``).

A run's ``can.log`` (or any log python-can reads) is fed into a host or an ECU built
as the run built it, off-line on the log's clock or onto a bus with the recorded
timing; the node's answers are compared with the recorded ones, frame by frame and
cycle by cycle. With the recording's settings a lockstep run's answers come back bit
for bit; with another estimator, controller or gain it is a what-if on the recorded
engine. One module per job:

=============  ==================================================================
``logs``       :func:`~ionspark.replay.logs.load_log` (every python-can format,
               what is unreadable counted), :class:`~ionspark.replay.logs.ReplayError`
``settings``   :func:`~ionspark.replay.settings.node_setup`: the run's settings from
               summary.json and the log, overrides, the node built by ``make_node``
``drive``      :func:`~ionspark.replay.drive.replay_offline`,
               :func:`~ionspark.replay.drive.replay_on_bus`
``compare``    :func:`~ionspark.replay.compare.compare`: frames bit for bit, the
               per-cycle table
``figure``     :func:`~ionspark.replay.figure.replay_figure`
``session``    :func:`~ionspark.replay.session.run_replay`: all of it, and the files
=============  ==================================================================
"""
