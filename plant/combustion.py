"""Combustion: Wiebe heat release and the burn-angle models of Publ. 7.

* Wiebe function and its parameters from the burn angles: Publ. 7 eq. 3 and the
  formulas for m and a that follow it. The flame-development angle dtd runs from
  ignition to 10 % burned, the rapid-burn angle dtb from 10 % to 85 %.
* Burn angles against ignition angle: Publ. 7 eq. 5.
* Operating-point trends (Table 2, Figs. 12-14) and environment effects.
* Cycle-to-cycle variation (Sec. 5.2, Figs. 10-11; Sec. 8): correlated normal
  draws whose spread and correlation grow with later ignition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from plant.params import MIN_BURN_ANGLE_DEG, BurnModel, Environment

LN_09 = math.log(1.0 - 0.10)
LN_015 = math.log(1.0 - 0.85)


@dataclass(frozen=True)
class Wiebe:
    """x_b(theta) = 1 - exp(-a ((theta - theta_ig)/dtheta)^(m+1)) (Publ. 7 eq. 3).

    The function is over-parameterised in (a, m, dtheta); dtheta is fixed to
    dtd + dtb here and a, m follow from the burn angles.
    """

    ignition_deg: float
    m: float
    a: float
    duration_deg: float

    @classmethod
    def from_burn_angles(cls, ignition_deg: float, dtd_deg: float, dtb_deg: float) -> Wiebe:
        if dtd_deg <= 0.0 or dtb_deg <= 0.0:
            raise ValueError(f"burn angles must be positive, got dtd={dtd_deg}, dtb={dtb_deg}")
        m = math.log(LN_09 / LN_015) / (math.log(dtd_deg) - math.log(dtd_deg + dtb_deg)) - 1.0
        duration = dtd_deg + dtb_deg
        a = -LN_09 * (duration / dtd_deg) ** (m + 1.0)
        return cls(ignition_deg, m, a, duration)

    def xb(self, theta_deg):
        u = np.clip((np.asarray(theta_deg, dtype=float) - self.ignition_deg) / self.duration_deg,
                    0.0, None)
        return 1.0 - np.exp(-self.a * u ** (self.m + 1.0))

    def angle_at(self, fraction: float) -> float:
        """Crank angle where x_b reaches ``fraction`` (inverse of eq. 3)."""
        return self.ignition_deg + self.duration_deg * (
            -math.log(1.0 - fraction) / self.a
        ) ** (1.0 / (self.m + 1.0))


def eq5_burn_angles(ignition_deg: float) -> tuple[float, float]:
    """Mean burn angles against the ignition angle, Publ. 7 eq. 5 (1500 rpm, 50 Nm).

    dtd = 0.0149 th^2 + 0.492 th + 26.7, dtb = 0.0156 th^2 + 0.978 th + 31.0,
    with th the ignition angle (negative before TDC).
    """
    th = ignition_deg
    dtd = 0.0149 * th * th + 0.492 * th + 26.7
    dtb = 0.0156 * th * th + 0.978 * th + 31.0
    return dtd, dtb


def operating_point_factor(burn: BurnModel, rpm: float, p_ivc_pa: float) -> float:
    """Multiplier on both burn angles for speed and load (Table 2 trends).

    Load: burn angles fall with load, as (p_ivc/p_ref)^load_exponent (Fig. 12,
    bottom). Speed, inside the measured range (1000-3500 rpm, Publ. 7 Sec. 5):
    they rise with speed at low speed and fall at high speed (Fig. 12, top), a
    log-quadratic hump peaking at ``speed_peak_rpm``, unity at the reference
    speed.

    Above ``speed_data_max_rpm`` the thesis has no data, and the hump must not
    be extrapolated: it would keep shortening the burn in crank degrees (by a
    quarter at 6000 rpm), i.e. the burn *time* would shrink faster than 1/N.
    The turbulent flame speed grows at most in proportion to the mean piston
    speed (u' ~ S_p, Heywood 1988 Sec. 9.3 and 14.5), so the burn angles in
    crank degrees cannot fall without bound; the flame-development angle
    in fact grows, roughly as N^(1/3) (Hires, Tabaczynski and Novak, SAE
    780232, the correlation Heywood's Sec. 9.3 reproduces), which is why MBT
    advances with speed on every production map. Beyond the data the factor
    is therefore continued as (N / speed_data_max_rpm)^speed_exponent_high
    from its value at the last measured speed.
    """
    load = (p_ivc_pa / burn.p_ivc_ref_pa) ** burn.load_exponent

    def hump(n: float) -> float:
        x = math.log(n / burn.speed_peak_rpm)
        return math.exp(-burn.speed_curvature * x * x)

    n_max = burn.speed_data_max_rpm
    speed = hump(n_max) * (rpm / n_max) ** burn.speed_exponent_high if rpm > n_max else hump(rpm)
    return load * speed / hump(burn.rpm_ref)


def environment_factor(env: Environment) -> float:
    """Water injection / humidity slows the burn (Publ. 4, Publ. 5 Sec. 6.4)."""
    return env.burn_scale * (1.0 + env.water_burn_factor * env.water)


def mean_burn_angles(
    burn: BurnModel, ignition_deg: float, rpm: float, p_ivc_pa: float, env: Environment
) -> tuple[float, float]:
    """Mean (dtd, dtb) in degrees for this cycle's conditions, before CCV."""
    if burn.mode == "fixed":
        dtd, dtb = burn.dtd_deg, burn.dtb_deg
        scale = environment_factor(env)
    elif burn.mode == "eq5":
        dtd, dtb = eq5_burn_angles(ignition_deg)
        scale = operating_point_factor(burn, rpm, p_ivc_pa) * environment_factor(env)
    else:
        raise ValueError(f"unknown burn model {burn.mode!r} (fixed, eq5)")
    return dtd * scale, dtb * scale


def ccv_spread(burn: BurnModel, ignition_deg: float) -> tuple[float, float, float]:
    """(sd_dtd, sd_dtb, rho) at this ignition angle: spread and correlation grow
    with later ignition (Publ. 7 Figs. 10 and 11)."""
    late = ignition_deg - burn.ccv_ref_ig_deg
    scale = min(max(1.0 + burn.ccv_sd_slope_per_deg * late, 0.4), 3.0)
    rho = min(max(burn.rho + burn.rho_slope_per_deg * late, 0.0), 0.9)
    return burn.sd_dtd_deg * scale, burn.sd_dtb_deg * scale, rho


def draw_burn_angles(
    burn: BurnModel,
    ignition_deg: float,
    mean_dtd: float,
    mean_dtb: float,
    rng: np.random.Generator,
) -> tuple[float, float]:
    """One cycle's (dtd, dtb): correlated normal around the means (Publ. 7 Sec. 8).

    Draws are floored at a few degrees: a burn cannot be instantaneous, and the
    floor lies many standard deviations out, so the statistics are unaffected.
    """
    sd_d, sd_b, rho = ccv_spread(burn, ignition_deg)
    z1, z2 = rng.standard_normal(2)
    dtd = mean_dtd + sd_d * z1
    dtb = mean_dtb + sd_b * (rho * z1 + math.sqrt(1.0 - rho * rho) * z2)
    return max(dtd, MIN_BURN_ANGLE_DEG), max(dtb, MIN_BURN_ANGLE_DEG)
