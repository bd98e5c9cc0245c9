"""Engine constants and model parameters: the one place they are written.

Everything is SI inside (m, m^3, Pa, K, J); crank angles in degrees with
0 = firing TDC of the cylinder and positive after TDC.

Sources
-------
* Geometry: SAAB 2.3 l NA engine, Publ. 6 Appendix Table 4 (B = S = 90 mm,
  l = 147 mm, a = 45 mm, r_c = 10.1, IVC 53 deg ABDC, EVO 50 deg BBDC).
  An engine of N cylinders (1-8, :func:`engine_of`) is N such cylinders: the
  same bore, stroke, rod, compression ratio and valve events, firing every
  720/N deg in its firing order (the usual orders: :data:`FIRING_ORDERS`).
  The physics of a cylinder does not depend on N; whole-engine quantities
  (displacement, torque) are N times a cylinder's.
* Nominal heat-release parameters: Publ. 7 Table 3 (2300 rpm, 50 Nm) and the
  datum sizes of Publ. 6 Table 2 (T_ivc 300 K, T_w 450 K, p_ivc 0.5 bar).
* gamma slopes b: Appendix A.2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

#: Cylinder counts the plant can run; the DBC's ``Cylinder`` signals carry 1-8.
MAX_CYLINDERS = 8
#: The usual firing order of an engine of each cylinder count (in-line 1-6, the
#: in-line 7 of odd-before-even, the cross-plane V8 of most European V8s).
FIRING_ORDERS: dict[int, tuple[int, ...]] = {
    1: (1,),
    2: (1, 2),
    3: (1, 3, 2),
    4: (1, 3, 4, 2),
    5: (1, 2, 4, 5, 3),
    6: (1, 5, 3, 6, 2, 4),
    7: (1, 3, 5, 7, 2, 4, 6),
    8: (1, 8, 4, 3, 6, 5, 7, 2),
}


class FiringOrderError(ValueError):
    """A firing order that is not a permutation of the engine's cylinders (one line)."""


def format_firing_order(order: tuple[int, ...]) -> str:
    return "-".join(str(c) for c in order)


def parse_firing_order(text: str) -> tuple[int, ...]:
    """``"1-8-4-3-6-5-7-2"`` (or commas) -> ``(1, 8, 4, 3, 6, 5, 7, 2)``."""
    parts = [p.strip() for p in text.replace(",", "-").split("-")]
    try:
        return tuple(int(p) for p in parts)
    except ValueError:
        raise FiringOrderError(f"firing order {text!r} is not cylinder numbers joined by '-' "
                               f"(e.g. 1-3-4-2)") from None


def check_firing_order(order: tuple[int, ...], cylinders: int) -> None:
    """Raise :class:`FiringOrderError` naming what is wrong unless ``order`` is a
    permutation of 1..``cylinders``."""
    shown = format_firing_order(order)
    if not 1 <= cylinders <= MAX_CYLINDERS:
        raise FiringOrderError(f"cylinders must be 1-{MAX_CYLINDERS}, not {cylinders}")
    if len(order) != cylinders:
        raise FiringOrderError(f"firing order {shown} has {len(order)} cylinders, the engine "
                               f"{cylinders}")
    def listed(cyls) -> str:
        return ", ".join(map(str, sorted(cyls)))

    outside = {c for c in order if not 1 <= c <= cylinders}
    problems = ([f"{listed(outside)} not in 1..{cylinders}"] if outside else []) + [
        f"{listed(cyls)} {what}" for cyls, what in (
            ({c for c in order if order.count(c) > 1}, "twice"),
            (set(range(1, cylinders + 1)) - set(order), "missing")) if cyls]
    if problems:
        raise FiringOrderError(f"firing order {shown} is not a permutation of 1..{cylinders}: "
                               f"{'; '.join(problems)}")


@dataclass(frozen=True)
class EngineGeometry:
    """Slider-crank geometry of one cylinder and the valve events (Publ. 6 Table 4),
    and the engine's cylinder count and firing order (a permutation of 1..N,
    checked: :class:`FiringOrderError`)."""

    bore_m: float = 0.090
    stroke_m: float = 0.090
    conrod_m: float = 0.147
    compression_ratio: float = 10.1
    cylinders: int = 4
    ivc_deg: float = -127.0  # intake valve closes 53 deg after BDC (-180 + 53)
    evo_deg: float = 130.0  # exhaust valve opens 50 deg before BDC (180 - 50)
    firing_order: tuple[int, ...] = FIRING_ORDERS[4]

    def __post_init__(self) -> None:
        check_firing_order(tuple(self.firing_order), self.cylinders)

    @property
    def firing_interval_deg(self) -> float:
        """Crank angle between two firings, evenly spaced over the 720 deg cycle."""
        return 720.0 / self.cylinders

    @property
    def crank_radius_m(self) -> float:
        return self.stroke_m / 2.0

    @property
    def piston_area_m2(self) -> float:
        return math.pi * self.bore_m**2 / 4.0

    @property
    def displacement_m3(self) -> float:
        """Swept volume of one cylinder (573 cm^3 for the SAAB 2.3 l)."""
        return self.piston_area_m2 * self.stroke_m

    @property
    def clearance_m3(self) -> float:
        """V_c from the compression ratio: r_c = (V_d + V_c) / V_c."""
        return self.displacement_m3 / (self.compression_ratio - 1.0)


SAAB_23 = EngineGeometry()


def engine_of(cylinders: int, firing_order: tuple[int, ...] | None = None) -> EngineGeometry:
    """An engine of ``cylinders`` SAAB 2.3 l cylinders firing in ``firing_order``
    (default: the usual order of :data:`FIRING_ORDERS`); a bad count or order is a
    :class:`FiringOrderError`."""
    if cylinders not in FIRING_ORDERS:
        raise FiringOrderError(f"cylinders must be 1-{MAX_CYLINDERS}, not {cylinders}")
    order = FIRING_ORDERS[cylinders] if firing_order is None else tuple(firing_order)
    return replace(SAAB_23, cylinders=cylinders, firing_order=order)


@dataclass(frozen=True)
class HeatReleaseParams:
    """Parameters of the single-zone model (Publ. 7 eq. 2, Appendix A).

    ``vcr_frac`` is the aggregate crevice volume as a fraction of the clearance
    volume (Table 3 gives 0.5 %). ``qin_j`` is the lumped m_f Q_HV eta_f.
    ``b_firing`` / ``b_motored`` are the gamma(T) slopes of A.2. ``c1`` scales the
    Woschni coefficient, ``c2`` the combustion-induced gas velocity (A.5).
    """

    gamma300: float = 1.34
    b_firing: float = -7.0e-5
    b_motored: float = -2.487e-4
    c1: float = 1.0
    c2: float = 0.5
    vcr_frac: float = 0.005
    qin_j: float = 600.0
    t_ivc_k: float = 300.0
    t_w_k: float = 450.0
    p_ivc_pa: float = 0.5e5


@dataclass(frozen=True)
class BurnModel:
    """How the burn angles of a cycle are chosen (Publ. 7 Sec. 5).

    ``mode`` is ``"fixed"`` (``dtd_deg``/``dtb_deg`` as given) or ``"eq5"``
    (Publ. 7 eq. 5 as a function of the ignition angle, scaled by the
    operating-point trends of Table 2 / Figs. 12-14 and by the environment).

    Cycle-to-cycle variation (Sec. 5.2, Figs. 10-11): (dtd, dtb) are drawn from a
    bivariate normal with standard deviations ``sd_dtd_deg``/``sd_dtb_deg`` and
    correlation ``rho`` at the reference ignition angle ``ccv_ref_ig_deg``; both
    spreads grow by ``ccv_sd_slope_per_deg`` per degree of later ignition and the
    correlation by ``rho_slope_per_deg``, as the thesis's data show.
    """

    mode: str = "fixed"
    dtd_deg: float = 23.0
    dtb_deg: float = 17.0
    ccv: bool = False
    sd_dtd_deg: float = 1.8
    sd_dtb_deg: float = 2.4
    rho: float = 0.55
    ccv_ref_ig_deg: float = -21.0
    ccv_sd_slope_per_deg: float = 0.03
    rho_slope_per_deg: float = 0.012
    rpm_ref: float = 2300.0
    p_ivc_ref_pa: float = 0.5e5
    load_exponent: float = -0.25  # burn angles shrink with load (Fig. 12, bottom)
    speed_curvature: float = 0.35  # burn angles peak at mid speed (Fig. 12, top)
    speed_peak_rpm: float = 2300.0
    speed_data_max_rpm: float = 3500.0  # the thesis's highest measured speed (Publ. 7 Sec. 5)
    speed_exponent_high: float = 1.0 / 3.0  # beyond it: burn angles ~ N^(1/3) (Hires et al.)


@dataclass(frozen=True)
class Environment:
    """Disturbances not measured by the ECU.

    ``water`` in [0, 1] is the water-injection / humidity level of Publ. 4 and
    Publ. 5 Sec. 6.4; at 1 it slows the burn by ``water_burn_factor`` (calibrated
    so that the mean PPP moves 4-5 deg later at fixed spark), removes
    ``water_qin_loss`` of the input energy and raises the manifold pressure by
    ``water_map_rise`` (the ~2 % the thesis measured at constant torque demand).
    ``c1_scale`` multiplies the heat-transfer coefficient C1, ``burn_scale``
    multiplies both burn angles (fuel quality, dilution, cylinder differences).
    """

    water: float = 0.0
    water_burn_factor: float = 0.18
    water_qin_loss: float = 0.02
    water_map_rise: float = 0.02
    c1_scale: float = 1.0
    burn_scale: float = 1.0


@dataclass(frozen=True)
class FrictionModel:
    """Friction and pumping for brake torque (stated model, not from the thesis).

    FMEP = f0 + f1 N + f2 N^2 with N in 1000 rpm (a Chen-Flynn-like quadratic
    in speed sized for a 2.3 l NA engine), PMEP = p_exhaust - p_manifold.
    """

    fmep0_pa: float = 0.60e5
    fmep1_pa: float = 0.15e5
    fmep2_pa: float = 0.02e5
    p_exhaust_pa: float = 1.05e5


@dataclass(frozen=True)
class SolverParams:
    """Fixed-step RK4 in crank angle; the step passed the convergence test in
    ``tests/test_pressure_model.py`` (halving it changes PPP by < 0.01 deg and
    work by < 0.05 %)."""

    step_deg: float = 1.0


@dataclass(frozen=True)
class ModelLimits:
    """The range the plant model is meant to cover; outside it the CLI refuses."""

    rpm_min: float = 500.0
    rpm_max: float = 7000.0
    map_kpa_min: float = 20.0
    map_kpa_max: float = 110.0
    sa_min_deg: float = -20.0  # 20 deg after TDC
    sa_max_deg: float = 60.0


LIMITS = ModelLimits()
#: The mass fractions burned whose crank angles describe a combustion (10, 45, 50, 85 %).
MFB_LEVELS = (0.10, 0.45, 0.50, 0.85)
#: The floor of a drawn burn angle, deg: cycle-to-cycle variation never makes a phase shorter.
MIN_BURN_ANGLE_DEG = 3.0


@dataclass(frozen=True)
class OperatingPoint:
    """Speed and manifold pressure; p_ivc follows MAP and Q_in the trapped air."""

    rpm: float = 2300.0
    map_kpa: float = 50.0


@dataclass(frozen=True)
class Preset:
    name: str
    geometry: EngineGeometry
    heat_release: HeatReleaseParams
    burn: BurnModel
    operating_point: OperatingPoint
    description: str


PRESETS: dict[str, Preset] = {
    "table3": Preset(
        name="table3",
        geometry=SAAB_23,
        heat_release=HeatReleaseParams(),
        burn=BurnModel(mode="fixed", dtd_deg=23.0, dtb_deg=17.0, ccv=True),
        operating_point=OperatingPoint(rpm=2300.0, map_kpa=50.0),
        description="Publ. 7 Table 3 nominal: 2300 rpm, 50 Nm, fixed burn angles 23/17 deg",
    ),
    "saab": Preset(
        name="saab",
        geometry=SAAB_23,
        heat_release=HeatReleaseParams(),
        burn=BurnModel(mode="eq5", ccv=True),
        operating_point=OperatingPoint(rpm=2300.0, map_kpa=50.0),
        description="running engine: burn angles from Publ. 7 eq. 5 with speed/load trends and CCV",
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r} (known: {', '.join(sorted(PRESETS))})") from None


def override(record, **changes):
    """``dataclasses.replace`` that ignores ``None`` values and rejects unknown names."""
    names = {f.name for f in fields(record)}
    unknown = set(changes) - names
    if unknown:
        raise ValueError(f"unknown parameter(s) {sorted(unknown)} for {type(record).__name__}")
    return replace(record, **{k: v for k, v in changes.items() if v is not None})


# ------------------------------------------------------------------ analysis of measured traces
#: Pressure units a measured trace may come in, Pa per unit.
PA_PER_UNIT = {"pa": 1.0, "kpa": 1e3, "bar": 1e5, "mbar": 1e2, "mpa": 1e6, "hpa": 1e2}
#: Pegging (absolute-pressure) methods of the heat-release analysis.
PEG_METHODS = ("model", "polytropic")
#: Parameters of the motored-cycle identification (Publ. 6 Table 2).
IDENTIFY_PARAMETERS = ("gamma300", "theta0_deg", "p0_pa", "pivc_pa", "gain", "c1", "tw_k", "tivc_k",
              "vc_m3", "vcr_m3")
#: Residuals the identification minimises (Publ. 6 eqs. 12 and 11).
IDENTIFY_RESIDUALS = ("pressure", "heat-release")
# The range of a value the caller gives a parameter (fixed, or the start of a
# free one): inside the domain of _valid with room to move, and the same ranges
# as the engine's own options (ionspark/cli/engine.py OPTION_RANGES). (low, high, unit)
IDENTIFY_VALUE_RANGES: dict[str, tuple[float, float, str]] = {
    "gamma300": (1.1, 1.45, ""),
    "theta0_deg": (-2.5, 2.5, "deg"),  # the fit's window keeps 3 deg inside IVC-EVO
    "p0_pa": (-5e5, 5e5, "Pa"),
    "pivc_pa": (5e3, 5e5, "Pa"),
    "gain": (0.2, 5.0, ""),
    "c1": (0.0, 10.0, ""),
    "tw_k": (300.0, 700.0, "K"),
    "tivc_k": (250.0, 600.0, "K"),
}
COMPRESSION_RATIO_RANGE = (4.0, 25.0)  # sets the range of vc_m3
