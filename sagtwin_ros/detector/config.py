"""The detector's configuration (``config/detector.yaml``): keys, defaults and their checks.

:func:`load_detector_config` reads and validates the file (every key named in its error);
:class:`DetectorConfig` holds the values for the CLI, the experiments and the detector node.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from sagtwin_ros.config import default_config_path, load_config, number, require
from sagtwin_ros.detector.base import (
    CONFIG_NAME,
    CORRELATION_REFERENCES,
    CV_PLACEHOLDER,
    MIN_WINDOW,
    VARIANCE_TESTS,
    check_int,
)
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.signals import CV_NAMES, MV_NAMES

#: Which twin errors feed the detector: the full closed loop, or the mill model fed the measured MVs.
ERROR_MODES: tuple[str, ...] = ("closed_loop", "plant_only")

_CONFIG_KEYS = (
    "n_d",
    "alpha",
    "min_valid",
    "horizon_step",
    "error_mode",
    "n_e_plus",
    "variance_test",
    "correlation_reference",
    "serial_correction",
    "explanatory",
    "m_d",
    "false_alarm_target",
    "false_alarm_horizon",
    "tail_fraction",
    "retrain_alpha",
    "retrain_holdout",
    "retrain_min_holdout",
    "max_m_d_windows",
    "reset_after_invalid",
    "calibration_data",
    "calibration_max_instants",
    "sensor_faults",
    "cusum",
    "cusum_k",
    "cusum_clip",
    "cusum_h",
)
#: Keys that may be left out of a configuration file (added after the first release): their defaults.
_OPTIONAL_KEYS: dict[str, Any] = {
    "max_m_d_windows": 20,
    "reset_after_invalid": 20,
    "sensor_faults": True,
    "cusum": True,
    "cusum_k": 0.75,
    "cusum_clip": 4.0,
    "cusum_h": None,
    "false_alarm_target": 0.1,
    "false_alarm_horizon": 86_400,
    "tail_fraction": 0.1,
    "retrain_alpha": 0.05,
    "retrain_holdout": 0.25,
    "retrain_min_holdout": 30,
    "calibration_data": "held_out",
    "calibration_max_instants": 100_000,
}

#: Which nominal data ``sagtwin calibrate`` runs Algorithm 1 on: the test set alone (the paper), or
#: the test set and every instant the mill model was not fitted on (:func:`~sagtwin_ros.scenarios.
#: nominal_segments`).
CALIBRATION_DATA: tuple[str, ...] = ("test", "held_out")


@dataclass(frozen=True)
class DetectorConfig:
    """Validated ``config/detector.yaml``.

    Attributes
    ----------
    n_d : int
        Window size ``N_D``, valid 30-s instants.
    alpha : float
        Significance level of each two-sided test.
    min_valid : int
        Minimum valid samples in the window for the tests to run.
    horizon_step : int
        Which horizon step's errors feed the detector (1 = 30 s ahead, 5 = 2.5 min ahead).
    error_mode : str
        ``"plant_only"`` (the NARX fed the measured MVs, the model that is retrained; default) or
        ``"closed_loop"`` (the whole twin).
    n_e_plus : int
        ``N_E^+``, extra instants of the retraining horizon ``N_E = M_D + N_E^+``.
    variance_test : str
        ``"f"`` or ``"brown_forsythe"``.
    correlation_reference : str
        ``"windows"`` (null law of ``atanh r`` from the training windows) or ``"global"`` (``r_T``).
    serial_correction : bool
        Effective window size from the training errors' autocorrelation in the mean and KS tests.
    explanatory : tuple of str
        Explanatory variables, historian column names; ``"cv"`` is the detector's own CV.
    m_d : dict of str to int or None
        Fixed ``M_D`` per CV column; None: calibrate with Algorithm 1 on the nominal test errors.
    false_alarm_target : float or None
        Expected false retrain requests per ``false_alarm_horizon`` instants that calibration aims
        at by extrapolating the nominal run lengths (:func:`run_length_tail`); None: Algorithm 1 alone.
    false_alarm_horizon : int
        Deployment horizon of that target, instants (86,400 = 30 days).
    tail_fraction : float
        Upper fraction of the nominal runs that the geometric tail is fitted on.
    retrain_alpha : float
        Significance of the retrain gate's one-sided Diebold-Mariano test.
    retrain_holdout : float
        Held-out fraction of the retraining window.
    retrain_min_holdout : int
        Minimum held-out instants.
    reset_after_invalid : int
        Online (tracking, the graph): after this many consecutive instants without a valid error
        (a stop, an outage, a manual period) the counters M and the windows are reset; 0 = never.
    sensor_faults : bool
        Check the measured signals for sensor faults (:mod:`sagtwin_ros.detector.sensor_faults`):
        the instants of a suspected fault are kept out of the detectors and of retraining.
    cusum : bool
        Run a two-sided CUSUM of the standardised errors beside Algorithm 1
        (:mod:`sagtwin_ros.detector.cusum`): it locates a lasting bias and its change point, and
        every retraining window then starts after that change point.
    cusum_k : float
        Allowance ``k`` of the CUSUM, robust sigmas of the training errors (half the smallest
        shift worth detecting).
    cusum_clip : float
        Standardised errors are clipped to +-``cusum_clip`` sigmas (one spike adds at most
        ``cusum_clip - cusum_k``).
    cusum_h : dict of str to float or None
        Fixed CUSUM threshold per CV column, sigmas; None: calibrated with ``M_D``.
    max_m_d_windows : int
        Calibration refuses an M_D above ``max_m_d_windows * n_d`` instants (a retrain that could
        only come after hours of consecutive rejections): the nominal test data were not nominal
        (a stop transient, a disturbance) or the model does not fit them.
    calibration_data : str
        ``"held_out"``: Algorithm 1 on the test set and on the nominal segments the mill model was
        not fitted on (held out for validation, or left out of the fit by ``narx.max_instants``);
        ``"test"``: the test set alone (the paper).
    calibration_max_instants : int
        With ``"held_out"``: at most this many nominal instants (the test set first, then the
        held-out segments in time order), 30-s instants.
    """

    n_d: int = 30
    alpha: float = 0.01
    min_valid: int = 20
    horizon_step: int = 1
    error_mode: str = "plant_only"
    n_e_plus: int = 60
    variance_test: str = "f"
    correlation_reference: str = "windows"
    serial_correction: bool = True
    explanatory: tuple[str, ...] = (CV_PLACEHOLDER, *MV_NAMES)
    m_d: dict[str, int | None] = field(default_factory=lambda: dict.fromkeys(CV_NAMES))
    false_alarm_target: float | None = 0.1
    false_alarm_horizon: int = 86_400
    tail_fraction: float = 0.1
    retrain_alpha: float = 0.05
    retrain_holdout: float = 0.25
    retrain_min_holdout: int = 30
    max_m_d_windows: int = 20
    reset_after_invalid: int = 20
    sensor_faults: bool = True
    cusum: bool = True
    cusum_k: float = 0.75
    cusum_clip: float = 4.0
    cusum_h: dict[str, float | None] = field(default_factory=lambda: dict.fromkeys(CV_NAMES))
    calibration_data: str = "held_out"
    calibration_max_instants: int = 100_000

    def explanatory_columns(self, cv: str) -> list[str]:
        """Historian columns of the explanatory variables for the detector of CV column ``cv``."""
        if cv not in CV_NAMES:
            raise SagtwinError(f"detector: unknown CV {cv!r}; expected one of {', '.join(CV_NAMES)}")
        return [cv if name == CV_PLACEHOLDER else name for name in self.explanatory]


def _choice(raw: Mapping[str, Any], key: str, choices: tuple[str, ...], where: str) -> str:
    value = require(raw, key, str, where)
    if value not in choices:
        raise SagtwinError(f"{where}.{key}: expected one of {', '.join(choices)}, got {value!r}")
    return str(value)


def load_detector_config(path: str | os.PathLike[str] | None = None) -> DetectorConfig:
    """Load and validate ``config/detector.yaml`` (or ``path``); one-line errors name the key.

    Units: ``n_d``, ``min_valid``, ``horizon_step``, ``n_e_plus`` and ``m_d`` in 30-s instants;
    ``alpha`` a probability in (0, 1).
    """
    where = str(path if path is not None else default_config_path(CONFIG_NAME))
    raw: Mapping[str, Any] = load_config(CONFIG_NAME, path)
    unknown = sorted(set(raw) - set(_CONFIG_KEYS))
    if unknown:
        raise SagtwinError(
            f"{where}: unknown key(s) {', '.join(map(str, unknown))}; known: {', '.join(_CONFIG_KEYS)}"
        )

    def integer(key: str, low: int, high: int | None = None) -> int:
        return check_int(require(raw, key, int, where), f"{where}.{key}", low, high)

    n_d = integer("n_d", MIN_WINDOW)
    alpha = require(raw, "alpha", float, where)
    if not (0.0 < alpha < 1.0):
        raise SagtwinError(f"{where}.alpha: must be in (0, 1), got {alpha}")
    min_valid = integer("min_valid", MIN_WINDOW, n_d)
    horizon_step = integer("horizon_step", 1)
    error_mode = require(raw, "error_mode", str, where)
    if error_mode not in ERROR_MODES:
        raise SagtwinError(
            f"{where}.error_mode: expected one of {', '.join(ERROR_MODES)}, got {error_mode!r}"
        )
    n_e_plus = integer("n_e_plus", 0)
    variance_test = require(raw, "variance_test", str, where)
    if variance_test not in VARIANCE_TESTS:
        raise SagtwinError(
            f"{where}.variance_test: expected one of {', '.join(VARIANCE_TESTS)}, got {variance_test!r}"
        )
    correlation_reference = require(raw, "correlation_reference", str, where)
    if correlation_reference not in CORRELATION_REFERENCES:
        raise SagtwinError(
            f"{where}.correlation_reference: expected one of {', '.join(CORRELATION_REFERENCES)},"
            f" got {correlation_reference!r}"
        )
    serial_correction = require(raw, "serial_correction", bool, where)
    names = require(raw, "explanatory", list, where)
    known = (CV_PLACEHOLDER, *CV_NAMES, *MV_NAMES)
    if not names:
        raise SagtwinError(f"{where}.explanatory: needs at least one variable")
    for name in names:
        if name not in known:
            raise SagtwinError(f"{where}.explanatory: {name!r} is not one of {', '.join(known)}")
    if len(set(names)) != len(names):
        raise SagtwinError(f"{where}.explanatory: a variable is listed twice")
    m_d_raw = require(raw, "m_d", dict, where)
    m_d: dict[str, int | None] = {}
    for cv in CV_NAMES:
        value = m_d_raw.get(cv)
        m_d[cv] = None if value is None else check_int(value, f"{where}.m_d.{cv}", 0)
    extra = sorted(set(m_d_raw) - set(CV_NAMES))
    if extra:
        raise SagtwinError(f"{where}.m_d: unknown CV(s) {', '.join(map(str, extra))}")
    raw = {**_OPTIONAL_KEYS, **raw}

    def fraction(key: str, closed: bool) -> float:
        value = require(raw, key, float, where)
        if not (0.0 < value < 1.0 or (closed and value == 1.0)):
            raise SagtwinError(f"{where}.{key}: must be in (0, {'1]' if closed else '1)'}, got {value}")
        return float(value)

    cusum_k = number(raw["cusum_k"], f"{where}.cusum_k")
    cusum_clip = number(raw["cusum_clip"], f"{where}.cusum_clip")
    if not (cusum_k >= 0.0 and cusum_clip > cusum_k):
        raise SagtwinError(
            f"{where}: need cusum_k >= 0 and cusum_clip > cusum_k (sigmas), got {cusum_k} and {cusum_clip}"
        )
    h_raw = raw["cusum_h"]
    cusum_h: dict[str, float | None] = dict.fromkeys(CV_NAMES)
    if h_raw is not None:
        if not isinstance(h_raw, Mapping):
            raise SagtwinError(f"{where}.cusum_h: expected null or a mapping CV -> sigmas, got {h_raw!r}")
        extra_h = sorted(set(h_raw) - set(CV_NAMES))
        if extra_h:
            raise SagtwinError(f"{where}.cusum_h: unknown CV(s) {', '.join(map(str, extra_h))}")
        for cv in CV_NAMES:
            v = h_raw.get(cv)
            if v is not None:
                cusum_h[cv] = number(v, f"{where}.cusum_h.{cv}")
                if not cusum_h[cv] > 0:
                    raise SagtwinError(f"{where}.cusum_h.{cv}: must be > 0 (sigmas) or null, got {v!r}")
    target = raw["false_alarm_target"]
    if target is not None:
        target = require(raw, "false_alarm_target", float, where)
        if not target > 0.0:
            raise SagtwinError(f"{where}.false_alarm_target: must be > 0 (or null), got {target}")
    return DetectorConfig(
        false_alarm_target=None if target is None else float(target),
        false_alarm_horizon=integer("false_alarm_horizon", 1),
        tail_fraction=fraction("tail_fraction", True),
        retrain_alpha=fraction("retrain_alpha", False),
        retrain_holdout=fraction("retrain_holdout", False),
        retrain_min_holdout=integer("retrain_min_holdout", 1),
        max_m_d_windows=integer("max_m_d_windows", 2),
        reset_after_invalid=integer("reset_after_invalid", 0),
        sensor_faults=bool(require(raw, "sensor_faults", bool, where)),
        cusum=bool(require(raw, "cusum", bool, where)),
        cusum_k=float(cusum_k),
        cusum_clip=float(cusum_clip),
        cusum_h=cusum_h,
        calibration_data=_choice(raw, "calibration_data", CALIBRATION_DATA, where),
        calibration_max_instants=integer("calibration_max_instants", 1),
        n_d=n_d,
        alpha=float(alpha),
        min_valid=min_valid,
        horizon_step=horizon_step,
        error_mode=error_mode,
        n_e_plus=n_e_plus,
        variance_test=variance_test,
        correlation_reference=correlation_reference,
        serial_correction=serial_correction,
        explanatory=tuple(str(s) for s in names),
        m_d=m_d,
    )
