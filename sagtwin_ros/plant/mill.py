"""Mechanistic SAG mill: le Roux et al. (2013) scaled to an industrial mill, plus bearing pressure.

States are volumes in m3 (le Roux's notation): ``X_mw`` water, ``X_ms`` solids below the grate
size (fines included), ``X_mf`` fines, ``X_mr`` rocks, ``X_mb`` balls. Rate constants are per
hour. Equations (``../shared/reference/sag-mill-model.md``)::

    phi  = sqrt(max(0, 1 - (1/eps_sv - 1) X_ms / X_mw))                 rheology factor
    V_mwo = V_V phi X_mw^2/(X_ms+X_mw),  V_mso = V_V phi X_mw X_ms/(X_ms+X_mw),  V_mfo likewise
    LOAD = X_mw + X_ms + X_mr + X_mb,   J_T = LOAD / v_mill
    Z_x = J_T / v_Pmax(a) - 1,   Z_r = phi / phi_Pmax - 1
    P   = P_max (1 - d_Pv Z_x^2 - 2 chi_P d_Pv d_Ps Z_x Z_r - d_Ps Z_r^2) a^alpha_P      kW
    RC  = P phi / (D_S phi_r h_r) X_mr / (X_mr + X_ms)                     rock consumption
    FP  = P / (D_S phi_f h (1 + alpha_phif (J_T - v_Pmax)))               fines production
    BC  = P phi / phi_b X_mb / (D_S (X_mr + X_ms) + D_B X_mb)             ball consumption

with ``a`` the fraction of critical speed, ``h`` the ore-hardness multiplier and
``h_r = h (1 + liner_breakage_loss * w)`` where ``w`` in [0, 1] is the liner wear (worn lifters
break rock less efficiently). The circuit is open (an SAG mill of an SABC circuit discharges
through its grate to a screen; no cyclone underflow returns to it).

Scaling to a mill: the size (``diameter_m``, ``v_mill``) and the nominal operating point (feed,
solids, speed, power, bearing pressure) are the plant's own and have no default (a missing key is
an error naming it); ``P_max``, the breakage constants (``phi_r``, ``phi_f``, ``phi_b``), ``V_V``
and the bearing-pressure gain are calibrated by :func:`calibrate` so that the nominal point of
the plant's ``plant.yaml`` (``config/plants/<name>/``) is an exact steady state. Absent holdups,
shell and liner masses and ball feed follow the mill volume and the feed (see the field
comments); the dimensionless shape parameters default to the reference mill's values.

Bearing pressure (kPa) measures the weight on the trunnion bearings::

    P_brg = brg_offset + brg_gain (M_shell + M_liner(w) + M_charge),
    M_charge = X_mw + D_S (X_ms + X_mr) + D_B X_mb    (t),   M_liner = M_liner_new (1 - liner_mass_loss w)

so that liner wear lowers pressure at equal charge.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

from sagtwin_ros.errors import SagtwinError

_NAN = float("nan")

#: Defaults that follow the mill volume ``v_mill`` (per m3 of mill volume) when a key is absent.
PER_MILL_VOLUME: dict[str, float] = {
    "m_shell_t": 750.0 / 700.0,  # t of shell per m3
    "m_liner_new_t": 480.0 / 700.0,  # t of new liners per m3
    "x_mw": 30.0 / 700.0,  # m3 of water held up per m3
    "x_mr": 75.0 / 700.0,  # m3 of rocks per m3
    "x_mb": 84.0 / 700.0,  # m3 of balls per m3
}
#: ``min_rotating_rpm`` when absent, as a fraction of the nominal speed (rpm/rpm).
MIN_ROTATING_FRACTION = 0.5 / 9.3
#: Grinding balls fed per tonne of ore when ``nominal.ball_feed_tph`` is absent, t/t (1 kg/t).
BALLS_PER_TONNE = 0.001


@dataclass(frozen=True)
class MillParams:
    """Parameters of the mill (units in the comments). NaN: the plant's own, no default."""

    diameter_m: float = _NAN  # inside liners, m; critical speed 42.3/sqrt(D) rpm (required)
    v_mill: float = _NAN  # m3, mill volume with new liners (required)
    liner_volume_gain: float = 0.03  # fractional volume gained at full liner wear
    alpha_f: float = 0.055  # fines fraction of the feed ore
    alpha_r: float = 0.465  # rock fraction of the feed ore (nominal; disturbed)
    eps_sv: float = 0.6  # max solids volume fraction of slurry at zero flow
    alpha_p: float = 1.0  # power exponent on the fraction of critical speed
    alpha_phif: float = 0.01  # change of phi_f with filling
    d_pv: float = 2.0  # power loss with volume filled
    d_ps: float = 0.5  # power loss with slurry rheology
    chi_p: float = 0.0  # cross term
    v_pmax_nominal: float = 0.38  # filling at maximum power, at the nominal speed
    v_pmax_speed_slope: float = -0.5  # d v_Pmax / d a (Hulbert: about -2.2 for his mill)
    phi_pmax: float = 0.57  # rheology factor at maximum power
    d_s: float = 3.2  # ore density, t/m3
    d_b: float = 7.85  # ball density, t/m3
    liner_breakage_loss: float = 0.2  # fractional rise of phi_r at full liner wear
    min_rotating_rpm: float = (
        _NAN  # below it the charge does not tumble (default MIN_ROTATING_FRACTION x speed)
    )
    # calibrated by calibrate():
    p_max: float = 0.0  # kW per unit fraction of critical speed
    v_v: float = 0.0  # 1/h, discharge constant
    phi_r: float = 0.0  # rock abrasion factor, kWh/t
    phi_f: float = 0.0  # energy per tonne of fines, kWh/t
    phi_b: float = 0.0  # steel abrasion factor, kWh/t
    a_nominal: float = 0.0  # fraction of critical speed at the nominal point
    # bearing pressure
    m_shell_t: float = _NAN  # t (default: PER_MILL_VOLUME x v_mill)
    m_liner_new_t: float = _NAN  # t, new liners (default: PER_MILL_VOLUME x v_mill)
    liner_mass_loss: float = 0.35  # fraction of liner mass lost at full wear
    brg_offset_kpa: float = 0.0  # kPa
    brg_gain_kpa_per_t: float = 0.0  # kPa/t (calibrated)

    @property
    def critical_rpm(self) -> float:
        """Critical speed, rpm."""
        return 42.3 / math.sqrt(self.diameter_m)


@dataclass(frozen=True)
class NominalPoint:
    """The nominal operating point the mill is calibrated to (an exact steady state).

    NaN: no default; the first five are required, the others follow the mill and the feed.
    """

    feed_tph: float = _NAN  # t/h (required)
    solids_pct: float = _NAN  # % solids by mass in the mill feed (required)
    speed_rpm: float = _NAN  # rpm (required)
    power_kw: float = _NAN  # kW (required)
    bearing_pressure_kpa: float = _NAN  # kPa, at liner_wear (required)
    ball_feed_tph: float = _NAN  # t/h of grinding balls (default BALLS_PER_TONNE x feed_tph)
    x_mw: float = _NAN  # m3 of water held up (default PER_MILL_VOLUME x v_mill)
    x_mr: float = _NAN  # m3 of rocks (default PER_MILL_VOLUME x v_mill)
    x_mb: float = _NAN  # m3 of balls (default PER_MILL_VOLUME x v_mill)
    fines_fraction: float = 0.30  # fines fraction of the discharged solids
    liner_wear: float = 0.5  # liner wear at which the pressure is calibrated


def _from_mapping(cls: type, data: Mapping[str, Any] | None, where: str) -> Any:
    names = {f.name for f in fields(cls)}
    obj = cls()
    if not data:
        return obj
    if not isinstance(data, Mapping):
        raise SagtwinError(f"{where}: expected a mapping")
    values = {}
    for key, val in data.items():
        if key not in names:
            raise SagtwinError(f"{where}: unknown parameter '{key}'")
        try:
            num = float(val)
        except (TypeError, ValueError):
            raise SagtwinError(f"{where}.{key}: not a number: {val!r}") from None
        if not math.isfinite(num):
            raise SagtwinError(f"{where}.{key}: must be finite, got {val!r}")
        values[key] = num
    return replace(obj, **values)


def params_from_config(
    mill: Mapping[str, Any] | None, nominal: Mapping[str, Any] | None
) -> tuple[MillParams, NominalPoint]:
    """Build and calibrate the parameters from the ``mill`` and ``nominal`` config sections.

    The mill's size and its nominal point are required (a one-line error names the missing key);
    absent masses, holdups and ball feed follow the volume and the feed (:data:`PER_MILL_VOLUME`,
    :data:`BALLS_PER_TONNE`).
    """
    p = _from_mapping(MillParams, mill, "plant.mill")
    n = _from_mapping(NominalPoint, nominal, "plant.nominal")
    for where, obj, keys in (
        ("plant.mill", p, ("diameter_m", "v_mill")),
        ("plant.nominal", n, ("feed_tph", "solids_pct", "speed_rpm", "power_kw", "bearing_pressure_kpa")),
    ):
        for key in keys:
            if math.isnan(getattr(obj, key)):
                raise SagtwinError(f"{where}: missing '{key}' (the mill's own; no default)")
    if p.diameter_m <= 0 or p.v_mill <= 0:
        raise SagtwinError("plant.mill: diameter_m and v_mill must be > 0")
    p = replace(
        p, **{k: PER_MILL_VOLUME[k] * p.v_mill for k in ("m_shell_t", "m_liner_new_t") if _absent(p, k)}
    )
    if _absent(p, "min_rotating_rpm"):
        p = replace(p, min_rotating_rpm=MIN_ROTATING_FRACTION * n.speed_rpm)
    fill = {k: PER_MILL_VOLUME[k] * p.v_mill for k in ("x_mw", "x_mr", "x_mb") if _absent(n, k)}
    if _absent(n, "ball_feed_tph"):
        fill["ball_feed_tph"] = BALLS_PER_TONNE * n.feed_tph
    n = replace(n, **fill)
    return calibrate(p, n), n


def _absent(obj: Any, key: str) -> bool:
    return math.isnan(getattr(obj, key))


def water_for_solids(feed_tph: float, solids_pct: float) -> float:
    """Water (m3/h, 1 t/m3) that gives ``solids_pct`` % solids by mass with ``feed_tph`` t/h ore."""
    return feed_tph * (100.0 - solids_pct) / solids_pct


def calibrate(p: MillParams, n: NominalPoint) -> MillParams:
    """Calibrate ``V_V``, ``P_max``, ``phi_r``, ``phi_f``, ``phi_b`` and the bearing gain so that
    the nominal point is a steady state of :func:`derivatives`."""
    if not 0 < n.solids_pct < 100 or n.feed_tph <= 0 or n.x_mw <= 0:
        raise SagtwinError("plant.nominal: need 0 < solids_pct < 100, feed_tph > 0, x_mw > 0")
    if n.speed_rpm <= 0 or n.power_kw <= 0 or n.bearing_pressure_kpa <= p.brg_offset_kpa:
        raise SagtwinError(
            "plant.nominal: need speed_rpm > 0, power_kw > 0, bearing_pressure_kpa > brg_offset_kpa"
        )
    water = water_for_solids(n.feed_tph, n.solids_pct)
    ore_v = n.feed_tph / p.d_s  # m3/h of ore, all of it leaves as solids at steady state
    x_ms = ore_v / water * n.x_mw  # discharge composition = mill slurry composition
    phi = _phi(p, x_ms, n.x_mw)
    if phi <= 0:
        raise SagtwinError("plant.nominal: slurry too thick (rheology factor 0); lower solids_pct")
    v_v = water / (phi * n.x_mw * n.x_mw / (x_ms + n.x_mw))
    a = n.speed_rpm / p.critical_rpm
    v_mill = p.v_mill * (1.0 + p.liner_volume_gain * n.liner_wear)
    load = n.x_mw + x_ms + n.x_mr + n.x_mb
    jt = load / v_mill
    v_pmax = p.v_pmax_nominal
    zx = jt / v_pmax - 1.0
    zr = phi / p.phi_pmax - 1.0
    shape = 1.0 - p.d_pv * zx * zx - 2.0 * p.chi_p * p.d_pv * p.d_ps * zx * zr - p.d_ps * zr * zr
    if shape <= 0:
        raise SagtwinError(
            f"plant.nominal: the filling J_T = {jt:.3f} is too far from mill.v_pmax_nominal = {v_pmax:g} "
            "for the power curve (d_pv, d_ps); check the holdups x_mw, x_mr, x_mb against v_mill"
        )
    p_max = n.power_kw / (shape * a**p.alpha_p)
    v_fr = ore_v * p.alpha_r
    rock_frac = n.x_mr / (n.x_mr + x_ms)
    hr = 1.0 + p.liner_breakage_loss * n.liner_wear
    phi_r = n.power_kw * phi / (p.d_s * v_fr * hr) * rock_frac
    v_ff = ore_v * p.alpha_f
    fines_out = n.fines_fraction * ore_v
    fp = fines_out - v_ff
    if fp <= 0:
        raise SagtwinError("plant.nominal.fines_fraction must exceed the feed's fines fraction")
    phi_f = n.power_kw / (p.d_s * fp * (1.0 + p.alpha_phif * (jt - v_pmax)))
    v_fb = n.ball_feed_tph / p.d_b
    phi_b = n.power_kw * phi / v_fb * n.x_mb / (p.d_s * (n.x_mr + x_ms) + p.d_b * n.x_mb)
    m_liner = p.m_liner_new_t * (1.0 - p.liner_mass_loss * n.liner_wear)
    m_charge = n.x_mw + p.d_s * (x_ms + n.x_mr) + p.d_b * n.x_mb
    gain = (n.bearing_pressure_kpa - p.brg_offset_kpa) / (p.m_shell_t + m_liner + m_charge)
    return replace(
        p,
        p_max=p_max,
        v_v=v_v,
        phi_r=phi_r,
        phi_f=phi_f,
        phi_b=phi_b,
        a_nominal=a,
        brg_gain_kpa_per_t=gain,
    )


def nominal_state(p: MillParams, n: NominalPoint) -> list[float]:
    """The steady-state holdups ``[X_mw, X_ms, X_mf, X_mr, X_mb]`` (m3) at the nominal point."""
    water = water_for_solids(n.feed_tph, n.solids_pct)
    x_ms = n.feed_tph / p.d_s / water * n.x_mw
    return [n.x_mw, x_ms, n.fines_fraction * x_ms, n.x_mr, n.x_mb]


def _phi(p: MillParams, x_ms: float, x_mw: float) -> float:
    if x_mw <= 0.0:
        return 0.0
    return math.sqrt(max(0.0, 1.0 - (1.0 / p.eps_sv - 1.0) * x_ms / x_mw))


class MillModel:
    """Fast scalar evaluation of the mill equations (pure Python floats, for the 5-s loop)."""

    def __init__(self, p: MillParams) -> None:
        self.p = p
        self._k_eps = 1.0 / p.eps_sv - 1.0
        self._inv_ds = 1.0 / p.d_s
        self._inv_db = 1.0 / p.d_b
        self._inv_crit = 1.0 / p.critical_rpm

    def evaluate(
        self, x: list[float], speed_rpm: float, hardness: float, wear: float
    ) -> tuple[float, float, float, float]:
        """Power (kW), bearing pressure (kPa), filling J_T (-) and rheology factor phi (-)."""
        p = self.p
        x_mw, x_ms, _x_mf, x_mr, x_mb = x
        r = 1.0 - self._k_eps * x_ms / x_mw if x_mw > 0.0 else 0.0
        phi = math.sqrt(r) if r > 0.0 else 0.0
        a = speed_rpm * self._inv_crit
        jt = (x_mw + x_ms + x_mr + x_mb) / (p.v_mill * (1.0 + p.liner_volume_gain * wear))
        if a > 0.0:
            v_pmax = p.v_pmax_nominal + p.v_pmax_speed_slope * (a - p.a_nominal)
            zx = jt / v_pmax - 1.0
            zr = phi / p.phi_pmax - 1.0
            shape = 1.0 - p.d_pv * zx * zx - 2.0 * p.chi_p * p.d_pv * p.d_ps * zx * zr - p.d_ps * zr * zr
            power = p.p_max * shape * a**p.alpha_p
            if power < 0.0:
                power = 0.0
        else:
            power = 0.0
        m_charge = x_mw + p.d_s * (x_ms + x_mr) + p.d_b * x_mb
        m_liner = p.m_liner_new_t * (1.0 - p.liner_mass_loss * wear)
        brg = p.brg_offset_kpa + p.brg_gain_kpa_per_t * (p.m_shell_t + m_liner + m_charge)
        return power, brg, jt, phi

    def derivatives(
        self,
        x: list[float],
        feed_tph: float,
        water_m3h: float,
        ball_feed_tph: float,
        alpha_r: float,
        power_kw: float,
        phi: float,
        jt: float,
        hardness: float,
        wear: float,
        rotating: bool,
    ) -> list[float]:
        """dX/dt (m3/h) of ``[X_mw, X_ms, X_mf, X_mr, X_mb]``; a stopped mill holds its charge."""
        p = self.p
        x_mw, x_ms, x_mf, x_mr, x_mb = x
        ore_v = feed_tph * self._inv_ds
        v_fs = ore_v * (1.0 - alpha_r)
        v_ff = ore_v * p.alpha_f
        v_fr = ore_v * alpha_r
        v_fb = ball_feed_tph * self._inv_db
        if rotating and x_mw + x_ms > 0.0:
            k = p.v_v * phi * x_mw / (x_ms + x_mw)
            v_mwo = k * x_mw
            v_mso = k * x_ms
            v_mfo = k * x_mf
            rock_frac = x_mr / (x_mr + x_ms) if x_mr + x_ms > 0.0 else 0.0
            h_r = hardness * (1.0 + p.liner_breakage_loss * wear)
            rc = power_kw * phi / (p.d_s * p.phi_r * h_r) * rock_frac
            fp = power_kw / (p.d_s * p.phi_f * hardness * (1.0 + p.alpha_phif * (jt - p.v_pmax_nominal)))
            denom = p.d_s * (x_mr + x_ms) + p.d_b * x_mb
            bc = power_kw * phi / p.phi_b * x_mb / denom if denom > 0.0 else 0.0
        else:
            v_mwo = v_mso = v_mfo = rc = fp = bc = 0.0
        return [
            water_m3h - v_mwo,
            v_fs - v_mso + rc,
            v_ff - v_mfo + fp,
            v_fr - rc,
            v_fb - bc,
        ]
