"""The lab's measurement chain for one cycle: ion current and pressure, sampled.

Simulated cycle -> ionization current (plant.ion) and measured pressure
(plant.sensors) -> the DAQ's 128 crank-triggered samples -> ADC counts with the
scaling the DBC defines for the buffer signals (the one place it is written).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from plant.daq import DAQ_THETA_DEG, AdcScale, from_counts, interp_into, sample, to_counts
from plant.engine import Cycle
from plant.ion import (
    DEFAULT_ION_PARAMS,
    IonModelParams,
    draw_ion_shape,
    draw_shape_vector,
    ion_current_ua,
    ion_kernel,
    kernel_flags,
    pack_params,
)
from plant.sensors import (
    PressureSensorParams,
    checked_step,
    measure_kernel,
    measure_pressure,
    sensor_normals,
    sensor_offset_pa,
    uniform_grid_step,
)

SI_PER_UNIT = {"bar": 1e5, "kPa": 1e3, "Pa": 1.0, "uA": 1.0}


@functools.cache
def adc_scales_from_dbc() -> dict[str, AdcScale]:
    """ADC scales of the ion (uA) and pressure (Pa) channels, read from the DBC."""
    from dbc.contract import load_contract

    contract = load_contract(None)
    scales = {}
    for kind in ("ion", "pressure"):
        factor, offset, max_count = contract.scaling(kind)
        spec = contract.buffer(kind, classic=False)
        header = {spec.codec.mux.name, spec.codec.cylinder.name, spec.codec.cycle.name}
        unit = next(s.unit for s in spec.message.signals if s.name not in header)
        to_si = SI_PER_UNIT[unit]
        scales[kind] = AdcScale(lsb=factor * to_si, offset=offset * to_si,
                                bits=int(max_count).bit_length())
        angles = spec.angles()
        if not np.array_equal(angles, DAQ_THETA_DEG):
            raise ValueError("the DBC's sample angles differ from the DAQ's trigger angles")
    return scales


DEFAULT_SENSOR = PressureSensorParams()


def _resample(theta: np.ndarray, values: np.ndarray) -> np.ndarray:
    """:func:`plant.daq.sample` of another channel of a trace whose range it
    has already checked (the same linear interpolation, without the check)."""
    return np.interp(DAQ_THETA_DEG, theta, np.asarray(values, dtype=float))


@dataclass(frozen=True)
class SampledChannels:
    theta_deg: np.ndarray
    ion_current_ua: np.ndarray
    ion_counts: np.ndarray
    pressure_measured_pa: np.ndarray
    pressure_counts: np.ndarray
    ion_scale: AdcScale

    @property
    def ion_adc_ua(self) -> np.ndarray:
        """The ion current as the ADC delivered it (quantised, the spike clipped)."""
        return from_counts(self.ion_counts, self.ion_scale)


# Status codes of _daq_chain: what the straightforward chain raised, and where.
_OK, _WINDOW, _GRID, _ION_NAN, _PRESSURE_NAN = range(5)


@njit(cache=True)
def _counts(values, lsb, offset, max_count, out):
    """:func:`plant.daq.to_counts` into ``out``; False if a value is NaN."""
    for k in range(len(values)):
        if math.isnan(values[k]):
            return False
    for k in range(len(values)):
        out[k] = np.uint16(min(max(np.rint((values[k] - offset) / lsb), 0.0), max_count))
    return True


@njit(cache=True, error_model="numpy")
def _daq_chain(theta, p, temp, gamma, daq_theta, ion_noise, spark_deg, rpm, combustion, dtd,
               sh, pp, sensor_z, offset_pa, chain, ion_offset_ua):
    """The whole per-cycle chain of :func:`measure_cycle` in one call (it was a
    dozen small numpy calls, each costing more in dispatch than in arithmetic):
    resample p, T, gamma at the trigger angles, the ion kernel there, the
    pressure sensor on the fine trace, resampled, and both ADCs. The same
    operations in the same order as the numpy chain, so the same numbers.

    ``sensor_z`` are the sensor's :func:`plant.sensors.sensor_normals` (their
    offset already scaled to ``offset_pa``), ``chain`` is :func:`_chain_vector`,
    ``ion_offset_ua`` the ion-sense circuit's offset this cycle.
    Returns (status, ion uA, ion counts, measured pressure Pa, pressure counts);
    status not _OK: nothing else is valid.
    """
    n = len(daq_theta)
    ion = np.empty(n)
    ion_counts = np.empty(n, np.uint16)
    p_meas = np.empty(n)
    p_counts = np.empty(n, np.uint16)
    lo, hi = daq_theta.min(), daq_theta.max()
    if n and (lo < theta[0] - 1e-9 or hi > theta[-1] + 1e-9):
        return _WINDOW, ion, ion_counts, p_meas, p_counts
    p_daq, temp_daq, gamma_daq = np.empty(n), np.empty(n), np.empty(n)
    interp_into(daq_theta, theta, p, p_daq)
    interp_into(daq_theta, theta, temp, temp_daq)
    interp_into(daq_theta, theta, gamma, gamma_daq)
    comps = np.empty((5, n))
    ion_kernel(daq_theta, p_daq, temp_daq, gamma_daq, ion_noise, spark_deg, rpm, combustion,
                dtd, sh, pp, comps)
    for k in range(n):  # the ion-sense circuit's DC offset (plant.ion_sense)
        ion[k] = comps[4, k] + ion_offset_ua
    tau_c_s = chain[_C_TAU]
    step = math.nan
    if not math.isnan(tau_c_s):
        step = uniform_grid_step(theta)
        if math.isnan(step):
            return _GRID, ion, ion_counts, p_meas, p_counts
    fine = np.empty(len(p))
    noise = np.empty(len(p))  # draw_sensor's noise: noise_std * z[1:]
    for k in range(len(p)):
        noise[k] = chain[_C_NOISE_STD] * sensor_z[k + 1]
    measure_kernel(theta, p, step, rpm, tau_c_s, chain[_C_GAIN], offset_pa, noise, fine)
    interp_into(daq_theta, theta, fine, p_meas)
    if not _counts(ion, chain[_C_ION_LSB], chain[_C_ION_OFFSET], chain[_C_ION_MAX], ion_counts):
        return _ION_NAN, ion, ion_counts, p_meas, p_counts
    if not _counts(p_meas, chain[_C_P_LSB], chain[_C_P_OFFSET], chain[_C_P_MAX], p_counts):
        return _PRESSURE_NAN, ion, ion_counts, p_meas, p_counts
    return _OK, ion, ion_counts, p_meas, p_counts


# Layout of the chain's constant vector (sensor and ADC records, packed once).
(_C_TAU, _C_GAIN, _C_NOISE_STD, _C_ION_LSB, _C_ION_OFFSET, _C_ION_MAX, _C_P_LSB, _C_P_OFFSET,
 _C_P_MAX) = range(9)
_chain_vectors: dict[tuple[int, int, int], tuple[tuple, np.ndarray]] = {}


def _chain_vector(sensor: PressureSensorParams, ion: AdcScale, pressure: AdcScale) -> np.ndarray:
    """The constants of :func:`_daq_chain`, kept per record triple (by identity,
    the records kept alive so that the ids stay theirs)."""
    key = (id(sensor), id(ion), id(pressure))
    hit = _chain_vectors.get(key)
    if hit is not None and hit[0][0] is sensor and hit[0][1] is ion and hit[0][2] is pressure:
        return hit[1]
    if len(_chain_vectors) >= 64:
        _chain_vectors.clear()
    vec = np.array([math.nan if sensor.tau_c_s is None else float(sensor.tau_c_s),
                    float(sensor.gain), float(sensor.noise_std_pa), ion.lsb, ion.offset,
                    ion.max_count, pressure.lsb, pressure.offset, pressure.max_count], dtype=float)
    vec.setflags(write=False)
    _chain_vectors[key] = ((sensor, ion, pressure), vec)
    return vec


def measure_cycle(
    cycle: Cycle,
    rng: np.random.Generator,
    scales: dict[str, AdcScale] | None = None,
    ion_params: IonModelParams = DEFAULT_ION_PARAMS,
    sensor: PressureSensorParams | None = None,
    burned: bool = True,
    ion_offset_ua: float = 0.0,
) -> SampledChannels:
    """Sample one cycle like the DAQ: 128 samples 1 deg apart from 33 deg BTDC.

    ``ion_offset_ua`` is the ion-sense circuit's DC offset this cycle
    (:class:`plant.ion_sense.IonOffsetDrift`), added to every ion sample.

    ``burned=False`` (or a motored trace with an ignition angle) is a spark
    that lit nothing: ignition spike and ringing, no ions.

    The numbers are those of :func:`measure_cycle_reference` (the chain written
    with the modules' public functions), computed in one kernel.
    """
    scales = scales or adc_scales_from_dbc()
    sensor = sensor or DEFAULT_SENSOR
    tr, r = cycle.trace, cycle.result
    # A misfire trace keeps the ignition angle when the spark fired (spike and
    # ringing, no ions) and has None when there was no spark at all.
    ignition = tr.ignition_deg
    dtd = None if r.misfire else r.dtd_deg
    theta = np.asarray(tr.theta_deg, dtype=float)
    p = np.asarray(tr.pressure_pa, dtype=float)
    # the draws in the order of the reference chain: the ion shape, then the sensor
    sh, noise = draw_shape_vector(rng, ion_params)
    z = sensor_normals(rng, len(p))  # draw_sensor's draws; the kernel scales the noise
    spark, combustion, with_noise = kernel_flags(ignition, dtd, True, ion_params,
                                                 burned and not r.misfire)
    ion_scale, p_scale = scales["ion"], scales["pressure"]
    status, ion, ion_counts, p_meas, p_counts = _daq_chain(
        theta, p, np.asarray(tr.temperature_k, dtype=float), np.asarray(tr.gamma, dtype=float),
        DAQ_THETA_DEG, noise if with_noise else _NO_NOISE,
        float(ignition) if spark else math.nan, float(tr.rpm), combustion,
        float(dtd) if combustion else math.nan, sh, pack_params(ion_params),
        z, sensor_offset_pa(z, sensor), _chain_vector(sensor, ion_scale, p_scale),
        float(ion_offset_ua))
    if status != _OK:
        _raise(status, theta)
    return SampledChannels(
        theta_deg=DAQ_THETA_DEG,
        ion_current_ua=ion,
        ion_counts=ion_counts,
        pressure_measured_pa=p_meas,
        pressure_counts=p_counts,
        ion_scale=ion_scale,
    )


_NO_NOISE = np.empty(0)


def _raise(status: int, theta: np.ndarray) -> None:
    """The error the reference chain raises for a status of :func:`_daq_chain`."""
    if status == _WINDOW:
        sample(theta, theta)  # raises the DAQ's message
    elif status == _GRID:
        checked_step(theta)  # raises the sensor's message
    raise ValueError("cannot convert NaN to ADC counts")


def measure_cycle_reference(
    cycle: Cycle,
    rng: np.random.Generator,
    scales: dict[str, AdcScale] | None = None,
    ion_params: IonModelParams = DEFAULT_ION_PARAMS,
    sensor: PressureSensorParams | None = None,
    burned: bool = True,
    ion_offset_ua: float = 0.0,
) -> SampledChannels:
    """:func:`measure_cycle` written with the modules' functions, one numpy call
    per step: the definition the fused kernel is tested against."""
    scales = scales or adc_scales_from_dbc()
    sensor = sensor or DEFAULT_SENSOR
    tr, r = cycle.trace, cycle.result
    ignition = tr.ignition_deg
    burned = burned and not r.misfire
    theta = np.asarray(tr.theta_deg, dtype=float)
    p_daq = sample(theta, tr.pressure_pa)  # checks that the DAQ window is inside the trace
    shape = draw_ion_shape(rng, ion_params)
    ion = ion_current_ua(DAQ_THETA_DEG, p_daq, _resample(theta, tr.temperature_k),
                         _resample(theta, tr.gamma), ignition, tr.rpm,
                         None if r.misfire else r.dtd_deg, shape, ion_params,
                         burned=burned) + ion_offset_ua
    p_meas = _resample(theta, measure_pressure(theta, tr.pressure_pa, tr.rpm, sensor, rng))
    return SampledChannels(
        theta_deg=DAQ_THETA_DEG,
        ion_current_ua=ion,
        ion_counts=to_counts(ion, scales["ion"]),
        pressure_measured_pa=p_meas,
        pressure_counts=to_counts(p_meas, scales["pressure"]),
        ion_scale=scales["ion"],
    )
