"""The Python API of ionspark: what ``ionspark run``, ``cycle``, ``estimate`` and
``study`` do, as functions that return their results.

Import it from the top of the package (``import ionspark``; the names are loaded on
first use, so ``import ionspark`` itself loads no numerics)::

    import ionspark

    r = ionspark.run_experiment("controller-on", cycles=120, seed=1, out="out/demo")
    print(r.summary["loop_health"], r.cycles["ppp_est_deg"][-5:])

    c = ionspark.simulate_cycle(25.0, rpm=1500, map_kpa=55, seed=1)
    e = ionspark.estimate(c.ion_current_ua, spark_advance_deg=25.0, rpm=1500)
    print(e.status, e.ppp_deg, "true", c.ppp_deg)

* :func:`run_experiment` -> :class:`Result`; :class:`IncompleteRun`,
  :class:`LoopWarning`, :func:`scenario_names`.
* :func:`simulate_cycle` -> :class:`SimulatedCycle`; :func:`estimate`,
  :func:`estimator_names`.
* :func:`study_efficiency`, :func:`study_range`, :func:`study_descriptors`.
* :func:`replay_log` -> :class:`ReplayResult`: a recorded log into the host or the ECU.

Errors a user can cause are ``ValueError``s with a one-line message
(:class:`LaunchError`, :class:`ScenarioError`, the plant's range checks), and an
unknown keyword a ``TypeError`` naming it.
"""

from __future__ import annotations

# re-exports (``import x as x``): the names ionspark exports lazily, whose list is
# written once, in ionspark/__init__.py
from ionspark import __all__ as __all__
from ionspark.api.engine import SimulatedCycle as SimulatedCycle
from ionspark.api.engine import estimate as estimate
from ionspark.api.engine import estimator_names as estimator_names
from ionspark.api.engine import simulate_cycle as simulate_cycle
from ionspark.api.experiment import IncompleteRun as IncompleteRun
from ionspark.api.experiment import LoopWarning as LoopWarning
from ionspark.api.experiment import Result as Result
from ionspark.api.experiment import run_experiment as run_experiment
from ionspark.api.experiment import scenario_names as scenario_names
from ionspark.api.replay import ReplayResult as ReplayResult
from ionspark.api.replay import replay_log as replay_log
from ionspark.api.studies import study_descriptors as study_descriptors
from ionspark.api.studies import study_efficiency as study_efficiency
from ionspark.api.studies import study_range as study_range
from ionspark.lab.errors import LaunchError as LaunchError
from ionspark.scenario import ScenarioError as ScenarioError
