"""``ionspark monitor``: a live view of a bus the nodes use.

=============  ================================================================
``state``      :class:`~ionspark.monitor.state.MonitorState`: fed frames, gives
               snapshots (pure: no thread, no terminal)
``view``       the snapshot as text: the tables' columns and cells, the strip
               chart's rows, :func:`~ionspark.monitor.view.snapshot_text`
``listen``     :class:`~ionspark.monitor.listen.BusListener`: the bus read in a
               thread, the state behind a lock, the bus shut down at the end
``app``        :class:`~ionspark.monitor.app.MonitorApp`: the textual dashboard
               (imported only by ``ionspark monitor`` without ``--snapshot``)
=============  ================================================================
"""
