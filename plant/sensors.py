"""The cylinder-pressure measurement chain (Publ. 6 Sec. 3.4-3.5).

Static model (Publ. 6 eq. 8): p_m = C p + p_0, the gain C fixed, the offset
p_0 new every cycle (charge leakage, thermal shock), plus white noise.

Dynamic model (Publ. 6 eq. 9): the charge amplifier leaks towards the mean of
its input, p_m(s) = C G(s) p(s) with G(s) = s / (s + 1/tau_c). Written as
G p = p - z with the low-pass state dz/dt = (p - z)/tau_c, it is discretised
exactly for an input that is linear between samples (first-order hold), with
dt = dtheta / (6 n) s per degree at n rpm. The state at the start of the trace
is the amplifier's steady state, the long-run mean of its input (see
:func:`leak_reference_pa`). The amplifier has no absolute level: its constant
part, -z(0), is an unknown per-cycle constant like p_0 and is folded into it,
and the initial value of eq. 9 is the true pressure (the thesis's p_in). What
is left is the intra-cycle drift Delta p(t) = z(t) - z(0), so that

    p_m = C (p - Delta p) + p_0 + noise,

which reduces to eq. 8 for tau_c -> infinity.

Pressures in Pa (the measured value is in the same units: what the lab's
calibrated chain would show).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class PressureSensorParams:
    """Gain C, per-cycle offset p_0 ~ N(offset_mean_pa, offset_std_pa), white
    noise std ``noise_std_pa`` per sample, and the charge-amplifier time
    constant ``tau_c_s`` (None: ideal amplifier, no leakage). The default
    2.2 s is the amplifier setting used in the lab (Publ. 6 Sec. 3.5); the
    offset spread (0.2 bar) and the noise (0.01 bar, under half an LSB of the
    DAQ's 0.025 bar) are stated choices."""

    gain: float = 1.0
    offset_mean_pa: float = 0.0
    offset_std_pa: float = 0.2e5
    noise_std_pa: float = 0.01e5
    tau_c_s: float | None = 2.2


@dataclass(frozen=True)
class SensorDraws:
    """One cycle's random draws: the offset p_0 (Pa) and per-sample noise (Pa)."""

    offset_pa: float
    noise_pa: np.ndarray | None = None


def draw_sensor(rng: np.random.Generator, n_samples: int,
                params: PressureSensorParams) -> SensorDraws:
    z = sensor_normals(rng, n_samples)
    return SensorDraws(sensor_offset_pa(z, params), params.noise_std_pa * z[1:])


def sensor_normals(rng: np.random.Generator, n_samples: int) -> np.ndarray:
    """The standard normals behind one cycle's :class:`SensorDraws`: [0] scales
    to the offset, [1:] to the noise. One batch: the same stream as a normal for
    the offset, then n for the noise."""
    return rng.standard_normal(1 + n_samples)


def sensor_offset_pa(z: np.ndarray, params: PressureSensorParams) -> float:
    """The offset p_0 of :func:`sensor_normals` ``z``; the noise is
    ``params.noise_std_pa * z[1:]``."""
    return float(params.offset_mean_pa + params.offset_std_pa * z[0])


@njit(cache=True)
def _leak_reference(th, p):
    span = th[-1] - th[0]
    closed = 0.0
    for k in range(len(p) - 1):
        closed += 0.5 * (p[k + 1] + p[k]) * (th[k + 1] - th[k])
    return (closed + p[0] * max(720.0 - span, 0.0)) / max(720.0, span)


def leak_reference_pa(theta_deg: np.ndarray, pressure_pa: np.ndarray) -> float:
    """Long-run mean of the cylinder pressure over the whole 720 deg cycle, the
    steady state of the leaking amplifier (tau_c >> one cycle). The closed part
    comes from the trace; during gas exchange the pressure is taken as the
    pressure at the start of the trace (IVC, near the intake pressure)."""
    return float(_leak_reference(np.asarray(theta_deg, dtype=float),
                                 np.asarray(pressure_pa, dtype=float)))


@njit(cache=True)
def uniform_grid_step(th):
    """The step of a uniform grid of >= 2 points, NaN if it is not one."""
    if len(th) < 2:
        return math.nan
    h0 = th[1] - th[0]
    lo = hi = h0
    for k in range(1, len(th) - 1):
        h = th[k + 1] - th[k]
        lo, hi = min(lo, h), max(hi, h)
    return h0 if hi - lo <= 1e-9 * abs(h0) else math.nan


@njit(cache=True)
def _drift(th, p, step, rpm, tau_c_s, z0, with_z0, out):
    """Delta p of :func:`leakage_drift_pa` into ``out``: the recursion of
    scipy.signal.lfilter (direct form II transposed) written out."""
    x = step / (6.0 * rpm) / tau_c_s
    phi = math.exp(-x)
    one_minus_phi = -math.expm1(-x)
    c = one_minus_phi / x
    if not with_z0:
        z0 = _leak_reference(th, p)
    b0, b1, a1 = 1.0 - c, c - phi, -phi
    # Initial condition so that z[0] = z0 (direct form II transposed state).
    state = phi * z0 + (c - phi) * p[0]
    out[0] = z0 - z0
    for k in range(1, len(p)):
        z = state + b0 * p[k]
        state = p[k] * b1 - z * a1
        out[k] = z - z0


def checked_step(th: np.ndarray) -> float:
    step = uniform_grid_step(th)
    if math.isnan(step):
        raise ValueError("leakage_drift_pa needs a uniform crank-angle grid of >= 2 points")
    return step


def leakage_drift_pa(theta_deg: np.ndarray, pressure_pa: np.ndarray, rpm: float, tau_c_s: float,
                     z0_pa: float | None = None) -> np.ndarray:
    """Drift Delta p = z - z(0) of the leaking charge amplifier, G p = p - z with
    G(s) = s/(s + 1/tau_c) (Publ. 6 eq. 9), on a uniform crank-angle grid.

    Exact first-order-hold discretisation of dz/dt = (p - z)/tau_c:
    z[k+1] = phi z[k] + (1 - c) p[k+1] + (c - phi) p[k], phi = exp(-h/tau),
    c = (1 - phi)/(h/tau), h = dtheta/(6 n).
    """
    th = np.asarray(theta_deg, dtype=float)
    p = np.asarray(pressure_pa, dtype=float)
    step = checked_step(th)
    out = np.empty_like(p)
    _drift(th, p, step, float(rpm), float(tau_c_s), 0.0 if z0_pa is None else float(z0_pa),
           z0_pa is not None, out)
    return out


@njit(cache=True)
def measure_kernel(th, p, step, rpm, tau_c_s, gain, offset, noise, out):
    """p_m = C (p - Delta p) + p_0 + noise; tau_c NaN: no leakage, noise empty: none."""
    if not math.isnan(tau_c_s):
        _drift(th, p, step, rpm, tau_c_s, 0.0, False, out)
        for k in range(len(p)):
            out[k] = p[k] - out[k]
    else:
        out[:] = p
    for k in range(len(p)):
        out[k] = gain * out[k] + offset
    if len(noise):
        for k in range(len(p)):
            out[k] = out[k] + noise[k]


_NO_NOISE = np.empty(0)


def measure_pressure(theta_deg: np.ndarray, pressure_pa: np.ndarray, rpm: float,
                     params: PressureSensorParams,
                     rng_or_draws: np.random.Generator | SensorDraws) -> np.ndarray:
    """Measured pressure p_m = C (p - Delta p) + p_0 + noise (Publ. 6 eqs. 8-9), in Pa.

    Run it on the whole fine trace (IVC to EVO, uniform grid) so the leakage
    sees the cycle's time history, then sample the result. ``rng_or_draws`` is
    a Generator (the draws are made here) or this cycle's :class:`SensorDraws`.
    """
    p = np.asarray(pressure_pa, dtype=float)
    if isinstance(rng_or_draws, SensorDraws):
        draws = rng_or_draws
    else:
        draws = draw_sensor(rng_or_draws, len(p), params)
    noise = _NO_NOISE
    if draws.noise_pa is not None:
        if len(draws.noise_pa) != len(p):
            raise ValueError(f"{len(draws.noise_pa)} noise samples for {len(p)} pressures")
        noise = np.asarray(draws.noise_pa, dtype=float)
    th = np.asarray(theta_deg, dtype=float)
    leaking = params.tau_c_s is not None
    step = checked_step(th) if leaking else math.nan
    out = np.empty_like(p)
    measure_kernel(th, p, step, float(rpm), float(params.tau_c_s) if leaking else math.nan,
             float(params.gain), float(draws.offset_pa), noise, out)
    return out
