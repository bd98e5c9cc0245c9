"""One simulated cycle (:func:`simulate_cycle`) and PPP estimates of ion currents
(:func:`estimate`): the plant's and the host's own code, without a bus."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # annotations only: the numerics are imported when a function runs
    import numpy as np

    from pc_host.estimators import Estimate, EstimateBatch
    from plant.descriptors import CycleResult
    from plant.measurement import SampledChannels
    from plant.pressure import CycleTrace


@dataclass(frozen=True, eq=False)
class SimulatedCycle:
    """One cycle of one cylinder as the plant simulates it and the DAQ samples it.

    Attributes
    ----------
    spark_advance_deg : float or None
        The spark, deg BTDC (None: no spark).
    rpm, map_kpa : float
        The operating point: engine speed, rpm; manifold pressure, kPa.
    theta_deg : numpy.ndarray
        The DAQ's 128 crank angles, deg ATDC (-33 ... 94, 1 deg apart).
    ion_current_ua : numpy.ndarray
        The ion current at ``theta_deg``, uA, as the host decodes it from the bus
        (ADC-quantised, the spark's spike clipped): what :func:`estimate` takes.
    pressure_pa : numpy.ndarray
        The measured cylinder pressure at ``theta_deg``, Pa (sensor noise, offset).
    result : plant.descriptors.CycleResult
        The truth of the cycle: ``ppp_deg`` (peak pressure position, deg ATDC),
        ``mfb10_deg`` ... ``mfb85_deg`` (mass fraction burned, deg ATDC),
        ``pr50_deg``, ``work_j`` (J), ``imep_bar`` (bar), ``torque_nm`` (brake, N m,
        the whole engine), ``indicated_torque_nm``, ``pmax_bar`` (bar), ``dtd_deg``
        and ``dtb_deg`` (flame-development and rapid-burn angles, deg), ``misfire``.
    trace : plant.pressure.CycleTrace
        The solver's trace: ``theta_deg`` (deg ATDC), ``pressure_pa`` (Pa),
        ``temperature_k`` (K), ``xb`` (mass fraction burned) ...
    channels : plant.measurement.SampledChannels
        The DAQ's channels in full: the analog ``ion_current_ua`` before the ADC,
        ``ion_counts`` and ``pressure_counts`` as the CAN buffers carry them.
    """

    spark_advance_deg: float | None
    rpm: float
    map_kpa: float
    theta_deg: np.ndarray
    ion_current_ua: np.ndarray
    pressure_pa: np.ndarray
    result: CycleResult
    trace: CycleTrace
    channels: SampledChannels

    @property
    def ppp_deg(self) -> float:
        """Peak pressure position, deg ATDC (the truth the host's estimate aims at)."""
        return self.result.ppp_deg

    @property
    def mfb50_deg(self) -> float:
        """Crank angle of 50 % mass fraction burned, deg ATDC."""
        return self.result.mfb50_deg

    @property
    def imep_bar(self) -> float:
        """Indicated mean effective pressure, bar."""
        return self.result.imep_bar

    @property
    def torque_nm(self) -> float:
        """Brake torque of the engine if every cylinder ran this cycle, N m."""
        return self.result.torque_nm

    @property
    def misfire(self) -> bool:
        """Nothing burned."""
        return self.result.misfire

    def descriptors(self) -> dict[str, Any]:
        """Every descriptor of :attr:`result` by name (deg, J, bar, N m)."""
        return self.result.to_dict()


def simulate_cycle(spark_advance_deg: float | None, *, rpm: float = 1500.0,
                   map_kpa: float = 55.0, preset: str = "saab", seed: int = 0,
                   ccv: bool = True, motored: bool = False,
                   water: float = 0.0) -> SimulatedCycle:
    """Simulate one engine cycle and sample it like the lab's DAQ (``ionspark cycle``).

    Parameters
    ----------
    spark_advance_deg : float or None
        Spark advance, deg BTDC (-20 to 60). None only with ``motored=True``.
    rpm : float, default 1500
        Engine speed, rpm (500 to 7000).
    map_kpa : float, default 55
        Manifold pressure, kPa (20 to 110).
    preset : str, default "saab"
        The engine's parameter preset (``plant.params.PRESETS``: "saab", the running
        engine of the closed-loop runs; "table3", Publ. 7's nominal one).
    seed : int, default 0
        Seed of the cycle-to-cycle variation, the ion-current shape and the noise.
    ccv : bool, default True
        Draw the burn angles with cycle-to-cycle variation (False: the mean ones).
    motored : bool, default False
        Nothing burns. With a spark advance the spark still fires (its spike and
        ringing are in the ion current: a misfire); with None, no spark at all.
    water : float, default 0
        Water injection / humidity level, 0 to 1.

    Returns
    -------
    SimulatedCycle
        The DAQ's samples (``theta_deg``, ``ion_current_ua``, ``pressure_pa``) and
        the cycle's truth (``ppp_deg``, ``mfb50_deg``, ``imep_bar``, ``torque_nm``,
        all of them in ``result``).

    Raises
    ------
    ValueError
        An input outside the model's range, an unknown preset, or a cycle the
        solver could not follow (the plant's own messages).

    Examples
    --------
    >>> import ionspark
    >>> c = ionspark.simulate_cycle(25.0, rpm=1500, map_kpa=55, seed=1)
    >>> round(c.ppp_deg, 1), c.ion_current_ua.shape
    (13.8, (128,))
    """
    import numpy as np

    from plant.engine import EngineConfig, check_finite, check_inputs, run_cycle
    from plant.measurement import measure_cycle
    from plant.params import override

    if spark_advance_deg is None and not motored:
        raise ValueError("give a spark advance (deg BTDC), or motored=True for a cycle "
                         "without spark")
    sa = None if spark_advance_deg is None else float(spark_advance_deg)
    check_inputs(float(rpm), float(map_kpa), sa)
    if not 0.0 <= water <= 1.0:  # also False for NaN
        raise ValueError(f"water must be within 0..1, got {water!r}")
    cfg = EngineConfig.from_preset(preset).with_operating_point(float(rpm), float(map_kpa))
    cfg = replace(cfg, environment=override(cfg.environment, water=float(water)))
    if not ccv:
        cfg = cfg.deterministic()
    rng = np.random.default_rng(seed)
    cycle = run_cycle(cfg, None if motored else sa, rng)
    check_finite(cycle.trace, None if motored else sa)  # before the DAQ: it cannot sample NaN
    if motored and sa is not None:  # the spark fired and lit nothing (as the plant's misfire)
        cycle = replace(cycle, trace=replace(cycle.trace, ignition_deg=-sa))
    channels = measure_cycle(cycle, rng, burned=not motored)
    return SimulatedCycle(spark_advance_deg=sa, rpm=float(rpm), map_kpa=float(map_kpa),
                          theta_deg=channels.theta_deg, ion_current_ua=channels.ion_adc_ua,
                          pressure_pa=channels.pressure_measured_pa, result=cycle.result,
                          trace=cycle.trace, channels=channels)


def estimator_names() -> tuple[str, ...]:
    """The host's PPP estimators by name (``method`` of :func:`estimate`).

    Returns
    -------
    tuple of str
        E.g. ``("kullback-raw", "kullback", "lsq2", "lsq3")``.
    """
    from pc_host.estimators import available_estimators

    return available_estimators()


def estimate(ion_current_ua, *, spark_advance_deg, rpm, theta_deg=None,
             method: str = "kullback", **options: Any) -> Estimate | EstimateBatch:
    """Estimate the peak pressure position from ion currents, as the host does.

    Parameters
    ----------
    ion_current_ua : array_like
        One buffer (1-D) or a batch (2-D, one row per cycle), uA or any unit
        proportional to it. Rows of a batch are consecutive cycles of one cylinder:
        the misfire test compares each row's charge with the running median of the
        rows before it, as the host does per cylinder (call once per cylinder).
    spark_advance_deg : float or array_like
        The spark of each cycle, deg BTDC (a number, or one per row).
    rpm : float or array_like
        Engine speed of each cycle, rpm (a number, or one per row).
    theta_deg : array_like, optional
        Crank angle of each sample, deg ATDC, evenly spaced; default the DAQ's 128
        angles -33 ... 94 (:attr:`SimulatedCycle.theta_deg`).
    method : str, default "kullback"
        The estimator (:func:`estimator_names`).
    **options
        The estimator's settings (:class:`pc_host.estimators.Estimator`), e.g.
        ``expected_charge_uadeg``, ``fit_min``, ``misfire_frac``.

    Returns
    -------
    pc_host.estimators.Estimate or pc_host.estimators.EstimateBatch
        For one buffer: ``ppp_deg`` (deg ATDC, NaN without an estimate), ``status``
        ("ok", "misfire", "no_post_flame", "poor_fit" or "failed") and ``fit`` (the
        model's measure of fit, at most 1). For a batch, the same as arrays, one per
        row (``status`` a str array); iterating it gives each row's ``Estimate``.

    Raises
    ------
    ValueError
        An unknown method, or shapes that do not match.
    TypeError
        An unknown estimator option.

    Examples
    --------
    >>> import ionspark
    >>> c = ionspark.simulate_cycle(25.0, seed=1)
    >>> e = ionspark.estimate(c.ion_current_ua, spark_advance_deg=25.0, rpm=1500)
    >>> e.status, round(e.ppp_deg - c.ppp_deg, 2)
    ('ok', 0.16)
    """
    import numpy as np

    from pc_host.estimate_io import THETA_DEG
    from pc_host.estimators import get_estimator

    est = get_estimator(method, **options)
    ion = np.asarray(ion_current_ua, dtype=float)
    theta = THETA_DEG if theta_deg is None else np.asarray(theta_deg, dtype=float)
    if ion.ndim not in (1, 2) or theta.ndim != 1 or ion.shape[-1] != theta.size:
        raise ValueError(f"ion_current_ua {ion.shape} needs a last axis of theta_deg's "
                         f"{theta.size} samples (a buffer, or one row per cycle)")
    if ion.ndim == 1:
        if np.ndim(spark_advance_deg) or np.ndim(rpm):
            raise ValueError("one buffer takes one spark_advance_deg and one rpm")
        return est.estimate(theta, ion, float(spark_advance_deg), float(rpm))
    rows = ion.shape[0]
    for name, value in (("spark_advance_deg", spark_advance_deg), ("rpm", rpm)):
        if np.shape(value) not in ((), (rows,)):
            raise ValueError(f"{name}: a number or one per row ({rows}), not shape "
                             f"{np.shape(value)}")
    return est.estimate_batch(theta, ion, spark_advance_deg, rpm)
