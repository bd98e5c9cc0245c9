"""Ionization current of one combustion (Publ. 1 Sec. 3 and 5, Publ. 5 Sec. 3).

Unit exception: the ion current is in microampere (uA), the unit of the ECU's
measurement chain and of the DBC; everything else is SI (Pa, K, s) with crank
angles in degrees (0 = firing TDC, positive after TDC).

The current is the sum of three phases plus measurement noise:

* **Ignition** (Publ. 1 Sec. 3.1, Publ. 2 Sec. 2.2): a large reversed-polarity
  spike at the spark (the ADC clips it at the bottom of its range) followed by
  a decaying oscillation of the coil. The whole phase lasts a fixed *time*,
  measured in the lab as 8 deg at 1500 rpm, so it ends at
  theta_end = theta_st + 8 deg * n / 1500 rpm (Publ. 2 eq. 1) and the current
  is exactly zero outside [theta_st, theta_end).
* **Flame front** (Publ. 1 Sec. 3.1 and Fig. 6): a peak of chemi-ions a fraction
  0.4-0.7 of the flame-development angle after the spark. It rises fast and
  decays more slowly (split Gaussian) with a small, slowly recombining tail;
  some cycles have a second peak (double flame front). Positions and widths
  scale with the cycle's flame-development angle dtd.
* **Post flame** (Publ. 1 eq. 1, Saitzkoff et al.): thermal ionisation of NO in
  burned gas that is compressed and expanded adiabatically from its maximum
  temperature T_m at the peak pressure p_m:

      I/I_m = (p/p_m)^-(1/2 - 3/4 (g-1)/g) exp(-E_i/(2 k T_m) [(p/p_m)^-((g-1)/g) - 1])

  It equals I_m exactly at the pressure peak, so the hump is centred on the
  PPP and is close to the Gaussian of Publ. 1 eq. 3. The amplitude I_m follows
  the same Saha law, I ~ p^-1/2 T^3/4 exp(-E_i/(2 k T)), between cycles, which
  makes it rise steeply with T_m and hence with load.

Speed: each phase scales with what it physically follows, so the trace
changes shape with speed without a speed parameter of its own. The ignition
phase lasts a fixed time and so grows in crank degrees (8 deg at 1500 rpm,
35 deg at 6500 rpm); the flame front follows the flame development, i.e. the
burn angles in crank degrees (plant.combustion: the thesis's speed trend up to
3500 rpm, growing as N^(1/3) beyond); the post flame follows the pressure and
temperature of the simulated cycle. At high speed the first flame-front peak
therefore lies inside the ignition window and only the post flame (and some
flame-front tail) is left after it, as in the thesis's own system at that
speed (see docs/high-speed.md for typical buffers at 1500 and 6000 rpm).
The ion-sense circuit's DC offset and drift are added by the DAQ chain
(plant.ion_sense), not here.

A cycle's random draws live in an :class:`IonShape` (see :func:`draw_ion_shape`);
:func:`deterministic_shape` gives the noise-free median cycle for tests. All
functions are pure: arrays and parameter records in, arrays out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from plant.daq import interp_into

BOLTZMANN_EV_PER_K = 8.617333262e-5  # k in eV/K

# Noise is defined on a fixed crank-angle lattice so that a cycle's noise is the
# same function of theta whichever grid (fine solver grid or DAQ grid) it is
# evaluated on.
NOISE_LATTICE_START_DEG = -180.0


@dataclass(frozen=True)
class IonModelParams:
    """Typical amplitudes, widths and probabilities of the ion-current model.

    Reference condition: the Publ. 7 Table 3 point (2300 rpm, p_ivc 0.5 bar,
    about 50 Nm), where the single-zone model peaks at ~21 bar; ``p_ref_pa`` is
    that peak pressure. Amplitudes are given there.

    Post flame (Publ. 1 eq. 1):
      ``ei_ev`` ionisation energy of NO (9.25 eV). ``tm_ref_k`` burned-gas
      temperature T_m at ``p_ref_pa``; T_m rises by ``tm_slope_k`` per e-fold of
      the peak pressure (more load, less residual dilution, hotter burned gas),
      plus a per-cycle jitter of ``tm_sd_k``, clipped to [tm_min_k, tm_max_k]
      and never below the mean-charge peak temperature plus ``tm_min_excess_k``.
      ``pf_amp_ref_ua`` is I_m at (p_ref, tm_ref); a per-cycle log-normal gain
      with log-sd ``pf_gain_sd_ln`` multiplies it. A cycle has a weak/missing
      post-flame hump with probability
      ``pf_weak_prob_max / (1 + (p_max / pf_weak_half_pa)^pf_weak_slope)``
      (rising as load falls, ~0.23 at the reference); its gain is then uniform on
      [0, pf_weak_gain_max]. The hump is switched on smoothly between the spark
      and ``pf_gate_frac`` * dtd after it (no burned gas at the plug before).
    Flame front:
      peak ``ff_amp_ref_ua`` at p_ref, times (p_max/p_ref)^ff_load_exponent and
      a log-normal gain (log-sd ``ff_gain_sd_ln``); position theta_ig +
      f * dtd with f ~ N(ff_pos_frac_mean, ff_pos_frac_sd) clipped to
      [ff_pos_frac_min, ff_pos_frac_max]; rise and decay standard deviations
      ``ff_rise_frac`` * dtd and ``ff_decay_frac`` * dtd (times a log-normal width
      gain, log-sd ``ff_width_sd_ln``); a tail of ``ff_tail_frac`` of the peak
      decaying with e-fold ``ff_tail_frac_dtd`` * dtd. A second peak occurs with
      probability ``double_prob``, offset U(double_offset_min, max) * dtd after the
      first, with amplitude ratio U(double_ratio_min, max).
    Ignition (Publ. 2 eq. 1):
      the phase ends ``ring_end_deg`` after the spark at ``ring_end_rpm``;
      a spike of ``spike_ua`` (negative) for ``spike_s``, then a ringing of
      amplitude ``ring_amp_ua``, period ``ring_period_s``, decay ``ring_decay_s``
      and per-cycle log-normal gain (log-sd ``ring_gain_sd_ln``), tapered to
      zero at theta_end.
    Noise: white on a 1 deg lattice (``noise_lattice_deg``) with standard
      deviation ``noise_std_ua`` (about 3 % of the reference flame-front peak),
      linearly interpolated between lattice points. It is measurement-chain
      noise, so it is also present in misfires unless ``noise_on_misfire`` is
      False.
    """

    p_ref_pa: float = 20.0e5
    ei_ev: float = 9.25
    tm_ref_k: float = 2600.0
    tm_slope_k: float = 200.0
    tm_sd_k: float = 35.0
    tm_min_k: float = 2300.0
    tm_max_k: float = 2950.0
    tm_min_excess_k: float = 200.0
    pf_amp_ref_ua: float = 9.0
    pf_gain_sd_ln: float = 0.2
    pf_weak_prob_max: float = 0.6
    pf_weak_half_pa: float = 18.0e5
    pf_weak_slope: float = 3.0
    pf_weak_gain_max: float = 0.2
    pf_gate_frac: float = 0.6
    ff_amp_ref_ua: float = 20.0
    ff_load_exponent: float = 0.25
    ff_gain_sd_ln: float = 0.25
    ff_pos_frac_mean: float = 0.55
    ff_pos_frac_sd: float = 0.06
    ff_pos_frac_min: float = 0.4
    ff_pos_frac_max: float = 0.7
    ff_rise_frac: float = 0.08
    ff_decay_frac: float = 0.15
    ff_width_sd_ln: float = 0.15
    ff_tail_frac: float = 0.12
    ff_tail_frac_dtd: float = 0.5
    double_prob: float = 0.3
    double_offset_min: float = 0.25
    double_offset_max: float = 0.45
    double_ratio_min: float = 0.5
    double_ratio_max: float = 1.0
    ring_end_deg: float = 8.0
    ring_end_rpm: float = 1500.0
    spike_ua: float = -80.0
    spike_s: float = 0.2e-3
    ring_amp_ua: float = 14.0
    ring_period_s: float = 0.2e-3
    ring_decay_s: float = 0.35e-3
    ring_gain_sd_ln: float = 0.1
    ring_taper_frac: float = 0.3
    noise_std_ua: float = 0.6
    noise_lattice_deg: float = 1.0
    noise_lattice_n: int = 361
    noise_on_misfire: bool = True


DEFAULT_ION_PARAMS = IonModelParams()


@dataclass(frozen=True)
class IonShape:
    """One cycle's random draws (all neutral in :func:`deterministic_shape`).

    Gains are multiplicative (median 1). ``pf_weak_u`` is a uniform draw: the
    post-flame hump is weak when it falls below the load-dependent probability
    of :func:`postflame_weak_probability`. ``noise`` holds standard-normal
    values on the noise lattice (None: no noise).
    """

    ff_gain: float = 1.0
    ff_pos_frac: float = DEFAULT_ION_PARAMS.ff_pos_frac_mean
    ff_width_gain: float = 1.0
    second_peak: bool = False
    second_offset_frac: float = 0.35
    second_ratio: float = 0.75
    pf_gain: float = 1.0
    tm_jitter_k: float = 0.0
    pf_weak_u: float = 1.0
    pf_weak_gain: float = 0.1
    ring_gain: float = 1.0
    noise: np.ndarray | None = field(default=None, compare=False, repr=False)


def deterministic_shape(params: IonModelParams = DEFAULT_ION_PARAMS) -> IonShape:
    """The noise-free median cycle: single flame-front peak, normal post flame."""
    return IonShape(ff_pos_frac=params.ff_pos_frac_mean)


def draw_ion_shape(
    rng: np.random.Generator, params: IonModelParams = DEFAULT_ION_PARAMS
) -> IonShape:
    """Draw one cycle's shape. The draw order is fixed, so a seeded generator
    reproduces the same sequence of cycles."""
    sh, noise = draw_shape_vector(rng, params)
    return IonShape(float(sh[_S_FF_GAIN]), float(sh[_S_FF_POS]), float(sh[_S_FF_WIDTH]),
                    bool(sh[_S_SECOND]), float(sh[_S_SECOND_OFFSET]),
                    float(sh[_S_SECOND_RATIO]), float(sh[_S_PF_GAIN]),
                    float(sh[_S_TM_JITTER]), float(sh[_S_WEAK_U]), float(sh[_S_WEAK_GAIN]),
                    float(sh[_S_RING_GAIN]), noise)


def draw_shape_vector(
    rng: np.random.Generator, params: IonModelParams = DEFAULT_ION_PARAMS
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`draw_ion_shape` as the kernel takes it: the draws packed in the
    order of ``_SHAPE_FIELDS`` (second_peak as 0.0/1.0) and the standard-normal
    noise lattice. The per-cycle DAQ chain uses it directly, without the
    record (building it and packing it again cost more than the draws)."""
    p = params
    # Drawn in batches; the stream is the same as one call per draw in this order:
    # 3 normal (gain, position, width), 3 uniform (second peak, its offset and
    # ratio), 2 normal (post-flame gain, T_m jitter), 2 uniform (weak, its gain),
    # then the ringing gain and the noise lattice (normal).
    # Python floats for the scalar arithmetic below (the same IEEE operations as
    # on numpy scalars, at a fraction of their overhead).
    z = rng.standard_normal(3).tolist()
    u = rng.random(3).tolist()
    z2 = rng.standard_normal(2).tolist()
    u2 = rng.random(2).tolist()
    z3 = rng.standard_normal(1 + p.noise_lattice_n)
    # The four log-normal gains in one np.exp: numpy's exp of an array equals
    # its exp of each element (and differs from math.exp in the last bit, so
    # it stays numpy's).
    ff_gain, width, pf_gain, ring_gain = np.exp(np.array((
        p.ff_gain_sd_ln * z[0], p.ff_width_sd_ln * z[2], p.pf_gain_sd_ln * z2[0],
        p.ring_gain_sd_ln * float(z3[0])))).tolist()
    pos = min(max(p.ff_pos_frac_mean + p.ff_pos_frac_sd * z[1], p.ff_pos_frac_min),
              p.ff_pos_frac_max)  # np.clip, without its scalar overhead
    second = 1.0 if u[0] < p.double_prob else 0.0
    # Generator.uniform(lo, hi) is lo + (hi - lo) * random()
    offset = p.double_offset_min + (p.double_offset_max - p.double_offset_min) * u[1]
    ratio = p.double_ratio_min + (p.double_ratio_max - p.double_ratio_min) * u[2]
    tm_jitter = p.tm_sd_k * z2[1]
    weak_gain = 0.0 + (p.pf_weak_gain_max - 0.0) * u2[1]
    sh = np.array((ff_gain, pos, width, second, offset, ratio, pf_gain, tm_jitter, u2[0],
                   weak_gain, ring_gain))  # in the order of _SHAPE_FIELDS
    return sh, z3[1:]


@dataclass(frozen=True)
class IonComponents:
    """The phases of one cycle's current (uA) on the evaluation grid, and the
    post-flame drivers actually used (T_m in K, p_m in Pa, its angle in deg)."""

    ignition: np.ndarray
    flame_front: np.ndarray
    post_flame: np.ndarray
    noise: np.ndarray
    tm_k: float = float("nan")
    pm_pa: float = float("nan")
    pm_deg: float = float("nan")
    pf_weak: bool = False

    @property
    def total(self) -> np.ndarray:
        return self.ignition + self.flame_front + self.post_flame + self.noise


# Fields of IonModelParams the kernel reads, in the order of the packed vector.
_KERNEL_PARAMS = (
    "p_ref_pa", "ei_ev", "tm_ref_k", "tm_slope_k", "tm_min_k", "tm_max_k", "tm_min_excess_k",
    "pf_amp_ref_ua", "pf_weak_prob_max", "pf_weak_half_pa", "pf_weak_slope", "pf_gate_frac",
    "ff_amp_ref_ua", "ff_load_exponent", "ff_rise_frac", "ff_decay_frac", "ff_tail_frac",
    "ff_tail_frac_dtd", "ring_end_deg", "ring_end_rpm", "spike_ua", "spike_s", "ring_amp_ua",
    "ring_period_s", "ring_decay_s", "ring_taper_frac", "noise_std_ua", "noise_lattice_deg",
)
(_P_REF, _EI, _TM_REF, _TM_SLOPE, _TM_MIN, _TM_MAX, _TM_EXCESS, _PF_AMP, _PF_WEAK_MAX,
 _PF_WEAK_HALF, _PF_WEAK_SLOPE, _PF_GATE, _FF_AMP, _FF_LOAD_EXP, _FF_RISE, _FF_DECAY, _FF_TAIL,
 _FF_TAIL_DTD, _RING_END_DEG, _RING_END_RPM, _SPIKE_UA, _SPIKE_S, _RING_AMP, _RING_PERIOD,
 _RING_DECAY, _RING_TAPER, _NOISE_STD, _NOISE_LATTICE) = range(len(_KERNEL_PARAMS))
# IonShape's draws in the order of the packed vector.
_SHAPE_FIELDS = ("ff_gain", "ff_pos_frac", "ff_width_gain", "second_peak", "second_offset_frac",
                 "second_ratio", "pf_gain", "tm_jitter_k", "pf_weak_u", "pf_weak_gain",
                 "ring_gain")
(_S_FF_GAIN, _S_FF_POS, _S_FF_WIDTH, _S_SECOND, _S_SECOND_OFFSET, _S_SECOND_RATIO, _S_PF_GAIN,
 _S_TM_JITTER, _S_WEAK_U, _S_WEAK_GAIN, _S_RING_GAIN) = range(len(_SHAPE_FIELDS))

_packed_params: dict[int, tuple[IonModelParams, np.ndarray]] = {}


def pack_params(params: IonModelParams) -> np.ndarray:
    """The kernel's parameter vector, kept per parameter record (by identity)."""
    hit = _packed_params.get(id(params))
    if hit is not None and hit[0] is params:
        return hit[1]
    if len(_packed_params) >= 64:
        _packed_params.clear()
    packed = np.array([float(getattr(params, f)) for f in _KERNEL_PARAMS])
    packed.setflags(write=False)
    _packed_params[id(params)] = (params, packed)  # the record is kept: its id stays unique
    return packed


@njit(cache=True)
def _ringing_end(spark_deg, rpm, end_deg, end_rpm):
    return spark_deg + end_deg * rpm / end_rpm


def ringing_end_deg(spark_deg: float, rpm: float, params: IonModelParams = DEFAULT_ION_PARAMS
                    ) -> float:
    """theta_end = theta_st + 8 deg * n / 1500 rpm (Publ. 2 eq. 1)."""
    return float(_ringing_end(spark_deg, rpm, params.ring_end_deg, params.ring_end_rpm))


@njit(cache=True)
def _weak_probability(p_max_pa, prob_max, half_pa, slope):
    x = (max(p_max_pa, 1.0) / half_pa) ** slope
    return prob_max / (1.0 + x)


def postflame_weak_probability(p_max_pa: float, params: IonModelParams = DEFAULT_ION_PARAMS
                               ) -> float:
    """Probability that a cycle's post-flame hump is weak or missing."""
    return float(_weak_probability(float(p_max_pa), params.pf_weak_prob_max,
                                   params.pf_weak_half_pa, params.pf_weak_slope))


@njit(cache=True)
def _burned_gas_temperature(p_max_pa, t_mean_max_k, jitter_k, tm_ref_k, tm_slope_k, p_ref_pa,
                            tm_min_k, tm_max_k, tm_min_excess_k):
    tm = tm_ref_k + tm_slope_k * math.log(p_max_pa / p_ref_pa) + jitter_k
    tm = min(max(tm, tm_min_k), tm_max_k)
    return max(tm, t_mean_max_k + tm_min_excess_k)


def burned_gas_temperature_k(p_max_pa: float, t_mean_max_k: float, jitter_k: float = 0.0,
                             params: IonModelParams = DEFAULT_ION_PARAMS) -> float:
    """T_m of Publ. 1 eq. 1: the burned gas at the plug (burned first, then
    compressed) is far hotter than the single-zone mean. Stated model:
    T_m = tm_ref + tm_slope ln(p_max/p_ref) + jitter, clipped, and at least
    ``tm_min_excess_k`` above the mean-charge peak temperature."""
    p = params
    return float(_burned_gas_temperature(float(p_max_pa), float(t_mean_max_k), float(jitter_k),
                                         p.tm_ref_k, p.tm_slope_k, p.p_ref_pa, p.tm_min_k,
                                         p.tm_max_k, p.tm_min_excess_k))


@njit(cache=True)
def saha_current_ratio(p_pa, t_k, p_ref_pa: float, t_ref_k: float, ei_ev: float):
    """I(p, T)/I(p_ref, T_ref) for thermal (Saha) ionisation of NO with the
    current carried at mobility ~ T/p: I ~ p^-1/2 T^3/4 exp(-E_i/(2 k T)).
    Along an adiabat T = T_m (p/p_m)^((g-1)/g) this is exactly Publ. 1 eq. 1.
    Floats or float arrays."""
    e2k = ei_ev / (2.0 * BOLTZMANN_EV_PER_K)
    return ((p_pa / p_ref_pa) ** -0.5 * (t_k / t_ref_k) ** 0.75
            * np.exp(-e2k * (1.0 / t_k - 1.0 / t_ref_k)))


@njit(cache=True)
def saitzkoff_ratio(p_over_pm, gamma: float, tm_k: float, ei_ev: float):
    """I/I_m of Publ. 1 eq. 1 for p/p_m in (0, 1] (a float or a float array)."""
    a = (gamma - 1.0) / gamma
    e2kt = ei_ev / (2.0 * BOLTZMANN_EV_PER_K * tm_k)
    return p_over_pm ** -(0.5 - 0.75 * a) * np.exp(-e2kt * (p_over_pm ** -a - 1.0))


@njit(cache=True)
def _peak(theta, y, start):
    """Maximum of y[start:] refined by a three-point parabola: (angle, value)."""
    i = start + np.argmax(y[start:])
    if 0 < i < len(y) - 1 and i > start:
        y0, y1, y2 = y[i - 1], y[i], y[i + 1]
        den = y0 - 2.0 * y1 + y2
        h0, h1 = theta[i] - theta[i - 1], theta[i + 1] - theta[i]
        if den < 0.0 and abs(h0 - h1) < 1e-9 * max(h0, 1.0):
            d = 0.5 * (y0 - y2) / den
            return theta[i] + d * h0, y1 - 0.25 * (y0 - y2) * d
    return theta[i], y[i]


@njit(cache=True)
def _smoothstep(x):
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


@njit(cache=True)
def _flame_peak(x, amp, rise, decay, tail_frac, tail_deg):
    """Split Gaussian (fast rise, slower decay) plus an exponential tail of slowly
    recombining ions, at x = theta - centre; its maximum is exactly ``amp`` at x = 0."""
    if x > 0.0:
        gauss = math.exp(-0.5 * (x / decay) ** 2)
        return amp * (gauss + tail_frac * (math.exp(-x / tail_deg) - gauss))
    return amp * math.exp(-0.5 * (x / rise) ** 2)


@njit(cache=True, error_model="numpy")
def ion_kernel(theta, pres, temp, gamma, noise, spark_deg, rpm, combustion, dtd, sh, pp, out):
    """The phases of one cycle on ``theta`` into ``out`` (5, n): ignition, flame
    front, post flame, noise and their sum. Returns (T_m, p_m, its angle, weak)."""
    n = len(theta)
    out[:, :] = 0.0
    tm = pm = pm_deg = math.nan
    weak = False
    if not math.isnan(spark_deg):
        # Ignition: the window [theta_st, theta_end); dt = dtheta / (6 n) s per degree.
        t_end = pp[_RING_END_DEG] / (6.0 * pp[_RING_END_RPM])  # s: 8 deg at 1500 rpm
        i0 = np.searchsorted(theta, spark_deg)
        i1 = np.searchsorted(theta, _ringing_end(spark_deg, rpm, pp[_RING_END_DEG],
                                                 pp[_RING_END_RPM]))
        gain = sh[_S_RING_GAIN]
        spike_s = pp[_SPIKE_S]
        for j in range(i0, i1):
            ts = (theta[j] - spark_deg) / (6.0 * rpm)
            if ts < spike_s:
                out[0, j] = pp[_SPIKE_UA]
                continue
            tr = ts - spike_s
            # Taper the last ``ring_taper_frac`` of the window to exactly zero at theta_end.
            u = min(max((tr / (t_end - spike_s) - 1.0) / pp[_RING_TAPER] + 1.0, 0.0), 1.0)
            out[0, j] = (-gain * pp[_RING_AMP] * math.exp(-tr / pp[_RING_DECAY])
                         * math.cos(2.0 * np.pi * tr / pp[_RING_PERIOD])
                         * math.cos(0.5 * np.pi * u) ** 2)
    if len(noise) and pp[_NOISE_STD] != 0.0:
        lattice = NOISE_LATTICE_START_DEG + pp[_NOISE_LATTICE] * np.arange(len(noise))
        interp_into(theta, lattice, noise, out[3])  # numba's np.interp is ~4x slower
        for j in range(n):
            out[3, j] = pp[_NOISE_STD] * out[3, j]
    if combustion:
        ig = spark_deg
        start = min(np.searchsorted(theta, ig), n - 1)
        pm_deg, pm = _peak(theta, pres, start)
        g_pm = np.interp(pm_deg, theta, gamma)
        tm = _burned_gas_temperature(pm, np.max(temp), sh[_S_TM_JITTER], pp[_TM_REF],
                                     pp[_TM_SLOPE], pp[_P_REF], pp[_TM_MIN], pp[_TM_MAX],
                                     pp[_TM_EXCESS])
        # Post flame: Publ. 1 eq. 1 scaled by the Saha amplitude law between cycles.
        weak = sh[_S_WEAK_U] < _weak_probability(pm, pp[_PF_WEAK_MAX], pp[_PF_WEAK_HALF],
                                                 pp[_PF_WEAK_SLOPE])
        gain = sh[_S_WEAK_GAIN] if weak else sh[_S_PF_GAIN]
        i_m = gain * pp[_PF_AMP] * saha_current_ratio(pm, tm, pp[_P_REF], pp[_TM_REF], pp[_EI])
        gate_deg = pp[_PF_GATE] * dtd
        for j in range(n):
            ratio = min(max(pres[j] / pm, 1e-6), 1.0)
            gate = _smoothstep((theta[j] - ig) / gate_deg)
            out[2, j] = i_m * gate * saitzkoff_ratio(ratio, g_pm, tm, pp[_EI])
        # Flame front: one or two decaying peaks 0.4-0.7 dtd after the spark.
        amp = sh[_S_FF_GAIN] * pp[_FF_AMP] * (pm / pp[_P_REF]) ** pp[_FF_LOAD_EXP]
        centre = ig + sh[_S_FF_POS] * dtd
        rise = pp[_FF_RISE] * dtd * sh[_S_FF_WIDTH]
        decay = pp[_FF_DECAY] * dtd * sh[_S_FF_WIDTH]
        tail = pp[_FF_TAIL_DTD] * dtd
        second = sh[_S_SECOND] != 0.0
        centre2 = centre + sh[_S_SECOND_OFFSET] * dtd
        amp2 = sh[_S_SECOND_RATIO] * amp
        for j in range(n):
            front = _flame_peak(theta[j] - centre, amp, rise, decay, pp[_FF_TAIL], tail)
            if second:
                front = front + _flame_peak(theta[j] - centre2, amp2, rise, decay, pp[_FF_TAIL],
                                            tail)
            out[1, j] = front * (1.0 if theta[j] >= ig else 0.0)  # no flame before the spark
    for j in range(n):
        out[4, j] = out[0, j] + out[1, j] + out[2, j] + out[3, j]
    return tm, pm, pm_deg, weak


_NO_NOISE = np.empty(0)


def kernel_flags(ignition_deg: float | None, dtd_deg: float | None, has_noise: bool,
                 params: IonModelParams, burned: bool) -> tuple[bool, bool, bool]:
    """(spark, combustion, with_noise) of one cycle, as the kernel reads them."""
    spark = ignition_deg is not None
    combustion = spark and burned and dtd_deg is not None and dtd_deg > 0.0
    with_noise = has_noise and (combustion or params.noise_on_misfire)
    return spark, combustion, with_noise


def _run_kernel(theta_deg, pressure_pa, temperature_k, gamma, ignition_deg, rpm, dtd_deg,
                shape: IonShape, params: IonModelParams, burned: bool):
    theta = np.asarray(theta_deg, dtype=float)
    spark, combustion, with_noise = kernel_flags(ignition_deg, dtd_deg, shape.noise is not None,
                                                 params, burned)
    sh = np.array((shape.ff_gain, shape.ff_pos_frac, shape.ff_width_gain, shape.second_peak,
                   shape.second_offset_frac, shape.second_ratio, shape.pf_gain,
                   shape.tm_jitter_k, shape.pf_weak_u, shape.pf_weak_gain, shape.ring_gain),
                  dtype=float)  # in the order of _SHAPE_FIELDS
    out = np.empty((5, len(theta)))
    info = ion_kernel(theta, np.asarray(pressure_pa, dtype=float),
                       np.asarray(temperature_k, dtype=float), np.asarray(gamma, dtype=float),
                       np.asarray(shape.noise, dtype=float) if with_noise else _NO_NOISE,
                       float(ignition_deg) if spark else math.nan, float(rpm), combustion,
                       float(dtd_deg) if combustion else math.nan, sh, pack_params(params), out)
    return out, info


def ion_components_ua(
    theta_deg: np.ndarray,
    pressure_pa: np.ndarray,
    temperature_k: np.ndarray,
    gamma: np.ndarray,
    ignition_deg: float | None,
    rpm: float,
    dtd_deg: float | None,
    shape: IonShape,
    params: IonModelParams = DEFAULT_ION_PARAMS,
    *,
    burned: bool = True,
) -> IonComponents:
    """The three phases and the noise of one cycle's ion current, in uA.

    ``theta_deg`` is any increasing grid (the solver's fine grid or the DAQ
    grid) and ``pressure_pa``, ``temperature_k`` (single-zone mean) and
    ``gamma`` the simulated cycle on it. ``ignition_deg`` None means no spark;
    ``burned`` False means the spark fired but the charge did not burn (misfire):
    both give no ions, the latter keeps the ignition spike and ringing.

    Post flame: p_m is the largest pressure from the spark on (parabola-refined,
    so the DAQ grid and the fine grid agree), gamma in eq. 1 is the trace's
    gamma at that angle (one adiabat), T_m from :func:`burned_gas_temperature_k`.
    """
    out, (tm, pm, pm_deg, weak) = _run_kernel(theta_deg, pressure_pa, temperature_k, gamma,
                                             ignition_deg, rpm, dtd_deg, shape, params, burned)
    return IonComponents(out[0], out[1], out[2], out[3], float(tm), float(pm), float(pm_deg),
                         bool(weak))


def ion_current_ua(
    theta_deg: np.ndarray,
    pressure_pa: np.ndarray,
    temperature_k: np.ndarray,
    gamma: np.ndarray,
    ignition_deg: float | None,
    rpm: float,
    dtd_deg: float | None,
    shape: IonShape,
    params: IonModelParams = DEFAULT_ION_PARAMS,
    *,
    burned: bool = True,
) -> np.ndarray:
    """Ion current in uA on ``theta_deg`` (sum of :func:`ion_components_ua`)."""
    return _run_kernel(theta_deg, pressure_pa, temperature_k, gamma, ignition_deg, rpm, dtd_deg,
                       shape, params, burned)[0][4]
