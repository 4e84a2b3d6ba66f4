"""The detectors of a calibrated model online: the training reference, M_D, N_E and the retrain hand-shake.

:func:`references` computes the training errors T per CV (:mod:`sagtwin_ros.detector`), dropping
explanatory variables constant over them; :func:`detector_setup` reads the model's M_D and N_E;
:class:`DetectorBank` runs one detector per CV and raises a :class:`RetrainRequest` when a counter
exceeds M_D, and resets the detectors when the outcome applies. One hand-shake for every loop.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from sagtwin_ros.detector import (
    DetectorVerdict,
    DisturbanceDetector,
    TrainingReference,
    constant_columns,
    load_detector_config,
)
from sagtwin_ros.detector.cusum import CusumDetector, CusumReference, CusumVerdict
from sagtwin_ros.detector.sensor_faults import SensorFault, SensorFaultCheck, SensorFaultReference
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online.prediction_errors import error_stream, explanatory_values
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.twin.dataset import Segment, load_dataset

if TYPE_CHECKING:
    from sagtwin_ros.twin.model_dir import TwinModel


def references(
    tm: TwinModel, train: Segment, horizon: int, names: list[str], mode: str = "closed_loop"
) -> dict[str, TrainingReference]:
    """The training errors T of the twin at ``horizon`` and their explanatory variables, per CV."""
    twin = tm.twin(steps=horizon)
    es = error_stream(twin, train, horizon, names, mode=mode)
    # An explanatory variable constant over the training errors (the speed of a fixed-speed mill)
    # has no correlation with them: it is dropped for both CVs (see explanatory_names).
    flat = np.zeros(len(names), dtype=bool)
    for j in range(len(CV_NAMES)):
        ok = np.isfinite(es.err[:, j]) & np.isfinite(es.expl[:, j, :]).all(axis=1)
        flat |= constant_columns(es.expl[ok, j, :])
    keep = np.flatnonzero(~flat)
    if keep.size == 0:
        raise SagtwinError(
            f"{train.source}: every explanatory variable of the detector ({', '.join(names)}) is constant "
            "over the training data; set 'explanatory' in detector.yaml"
        )
    kept = [names[i] for i in keep]
    return {cv: TrainingReference(es.err[:, j], es.expl[:, j, keep], kept) for j, cv in enumerate(CV_NAMES)}


def explanatory_names(refs: dict[str, TrainingReference]) -> list[str]:
    """The explanatory variables the detectors of ``refs`` use (those of the config that are not
    constant over the training data; :func:`references` drops the constant ones)."""
    return list(refs[CV_NAMES[0]].names)


def dropped_explanatory(refs: dict[str, TrainingReference], configured: list[str]) -> list[str]:
    """One-line notes for the configured explanatory variables that :func:`references` dropped."""
    used = set(explanatory_names(refs))
    return [
        f"explanatory variable {n} is constant over the training data (e.g. a fixed-speed mill): "
        "dropped from the detectors' correlation test"
        for n in configured
        if n not in used
    ]


#: The detector settings a model was calibrated with, copied into its directory by calibrate.
DETECTOR_FILE = "detector.yaml"


def model_detector_config(tm: TwinModel, config: str | os.PathLike[str] | None = None) -> Any:
    """The detector settings of a model: ``config`` if given, else the file calibrate stored in the
    model directory, else the shipped default."""
    if config is None and (Path(tm.path) / DETECTOR_FILE).is_file():
        config = Path(tm.path) / DETECTOR_FILE
    return load_detector_config(config)


def detector_setup(
    tm: TwinModel, config: str | os.PathLike[str] | None
) -> tuple[Any, dict[str, int], dict[str, int]]:
    det_cfg = model_detector_config(tm, config)
    stored = tm.metadata.get("detector", {}).get("m_d", {})
    if not isinstance(stored, dict):
        raise SagtwinError(f"{tm.path}/metadata.json: detector.m_d must be a mapping CV -> instants")
    m_d: dict[str, int] = {}
    for cv in CV_NAMES:
        value = stored.get(cv)
        if value is None:
            value = det_cfg.m_d.get(cv) or 0
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise SagtwinError(
                f"{tm.path}/metadata.json: detector.m_d.{cv} must be a non-negative integer, got {value!r}"
                " (re-run 'sagtwin calibrate')"
            )
        m_d[cv] = int(value)
    if not all(m_d.values()):
        raise SagtwinError(
            f"{tm.path}: no M_D stored; run 'sagtwin calibrate --model {tm.path} --dataset DIR' first"
        )
    n_e = {cv: m_d[cv] + int(det_cfg.n_e_plus) for cv in CV_NAMES}
    if det_cfg.cusum:
        stored_h = tm.metadata.get("detector", {}).get("cusum_h", {})
        if not isinstance(stored_h, dict):
            raise SagtwinError(f"{tm.path}/metadata.json: detector.cusum_h must be a mapping CV -> sigmas")
        h: dict[str, float | None] = {}
        for cv in CV_NAMES:
            value = det_cfg.cusum_h.get(cv)
            if value is None:
                value = stored_h.get(cv)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise SagtwinError(
                    f"{tm.path}: no CUSUM threshold for {cv} (detector.cusum_h); re-run 'sagtwin calibrate "
                    f"--model {tm.path} --dataset DIR', or set cusum_h or cusum: false in detector.yaml"
                )
            h[cv] = float(value)
        det_cfg = replace(det_cfg, cusum_h=h)
    return det_cfg, m_d, n_e


@dataclass
class RetrainRequest:
    """A detector's retrain request for the error of instant ``k`` (absolute)."""

    cv: str
    k: int
    reason: str
    n_e: int
    status: DetectorVerdict


class DetectorBank:
    """One :class:`~sagtwin_ros.detector.DisturbanceDetector` per CV and the retrain hand-shake.

    ``update`` feeds the errors of one instant to both detectors (NaN = skipped). The first CV
    whose counter exceeds M_D asks for a retrain. ``refused_now`` / ``outcome`` reset the
    detectors; the batched :func:`sagtwin_ros.online.run.track` and :func:`run_tracking` use it alike.

    With ``sensors`` (the reference of :mod:`sagtwin_ros.detector.sensor_faults`) the measured
    signals of every instant are checked for sensor faults first. While one is suspected
    (``sensor_faults``) the instant's errors are kept out of the detectors (skipped, as a dropout):
    a broken instrument is reported, never counted as a process change nor retrained on; when a
    fault is first suspected the windows are cleared of the errors since it began.
    """

    def __init__(
        self,
        refs: dict[str, TrainingReference],
        det_cfg: Any,
        m_d: dict[str, int],
        n_e: dict[str, int],
        sensors: SensorFaultReference | None = None,
    ) -> None:
        self.cfg = det_cfg
        self.m_d = dict(m_d)
        self.n_e = dict(n_e)
        self.names = explanatory_names(refs)
        self.detectors = {
            cv: DisturbanceDetector.from_config(refs[cv], det_cfg, cv=cv, m_d=m_d[cv]) for cv in CV_NAMES
        }
        self.reset_after = int(getattr(det_cfg, "reset_after_invalid", 20))
        self._invalid = 0
        self.resets = 0
        self.sensor_check = SensorFaultCheck(sensors) if sensors is not None else None
        self.sensor_faults: list[SensorFault] = []  #: suspected at the last instant
        self.sensor_blocked = 0  #: instants kept out of the detectors for a suspected sensor fault
        self.sensor_first: dict[str, float] = {}  #: "<signal> <kind>" -> first instant suspected, s
        self.cusums: dict[str, CusumDetector] = {}
        if getattr(det_cfg, "cusum", False):
            h = det_cfg.cusum_h
            if any(h.get(cv) is None for cv in CV_NAMES):
                raise SagtwinError(
                    "detector: cusum is on but no threshold cusum_h is known (calibrate the model, or set "
                    "cusum_h or cusum: false in detector.yaml)"
                )
            self.cusums = {
                cv: CusumDetector(
                    CusumReference.fit(refs[cv].sorted_errors),
                    k=det_cfg.cusum_k,
                    clip=det_cfg.cusum_clip,
                    h=float(h[cv]),
                )
                for cv in CV_NAMES
            }
        self.cusum_status: dict[str, CusumVerdict | None] = dict.fromkeys(CV_NAMES)  #: the last instant's
        self.changes: list[dict[str, Any]] = []  #: each change the CUSUM located (at its first alarm)
        self._located: dict[str, bool] = dict.fromkeys(CV_NAMES, False)  # the open excursion alarmed
        self._cusum_pending: dict[str, bool] = dict.fromkeys(CV_NAMES, False)
        self._held: dict[str, str] = {}  # cv -> Algorithm 1's reason, waiting for a window after the change

    def explanatory(self, y: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(2, J) explanatory variables of an instant (``cv`` = the CV's own value)."""
        return explanatory_values(
            np.asarray(y, dtype=float)[None], np.asarray(u, dtype=float)[None], self.names
        )[0]

    def update(
        self, k: int, err: np.ndarray, y: np.ndarray, u: np.ndarray, t_s: float | None = None
    ) -> tuple[list[DetectorVerdict], RetrainRequest | None]:
        """Both detectors' status for instant ``k`` (stamped ``t_s``, s) and the retrain request it
        raises, if any; ``y`` and ``u`` are the instant's measured CVs and MVs."""
        measured = np.concatenate([np.asarray(y, dtype=float), np.asarray(u, dtype=float)])
        return self.update_values(k, err, self.explanatory(y, u), measured, t_s)

    def update_values(
        self,
        k: int,
        err: np.ndarray,
        expl: np.ndarray,
        measured: np.ndarray | None = None,
        t_s: float | None = None,
    ) -> tuple[list[DetectorVerdict], RetrainRequest | None]:
        """:meth:`update` with the instant's explanatory variables ``expl`` (2, J) already laid out
        (:func:`~sagtwin_ros.online.prediction_errors.explanatory_values`, the batched path)."""
        if self.sensor_check is not None and measured is not None and t_s is not None:
            before = bool(self.sensor_faults)
            self.sensor_faults = self.sensor_check.update(float(t_s), measured)
            for f in self.sensor_faults:
                self.sensor_first.setdefault(f"{f.signal} {f.kind}", f.since_s)
            if self.sensor_faults:
                if not before:  # the errors since the fault began leave the windows
                    for cv, d in self.detectors.items():
                        if not d.retrain_pending:
                            d.reset(clear_window=True)
                        self._reset_cusum(cv)
                err = np.full(len(CV_NAMES), np.nan)
                self.sensor_blocked += 1
        if np.isfinite(np.asarray(err, dtype=float)).any():
            if self.reset_after and self._invalid >= self.reset_after:
                # a stop, an outage, a manual period: the errors before and after it are not one
                # run, and the window must fill again with the mill's current behaviour
                for cv, d in self.detectors.items():
                    if not d.retrain_pending:
                        d.reset(clear_window=True)
                    self._reset_cusum(cv)
                self.resets += 1
            self._invalid = 0
        else:
            self._invalid += 1
        out: list[DetectorVerdict] = []
        req: RetrainRequest | None = None
        for j, cv in enumerate(CV_NAMES):
            e = float(err[j])
            x = expl[j] if np.isfinite(expl[j]).all() else np.full(len(self.names), np.nan)
            st = self.detectors[cv].update(e, x)
            out.append(st)
            if st.retrain:
                self._held[cv] = f"M {st.m} > M_D {st.m_d}: {', '.join(st.rejected) or 'tests'} rejected"
            cu = self._update_cusum(cv, e, t_s)
            if req is None and math.isfinite(e):  # never on a skipped instant (its row is no data)
                req = self._request(cv, k, st, cu)
        return out, req

    # ---- checkpoint ------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """The counters beyond the windows (JSON-able): M and the pending flags per CV, the CUSUMs,
        the located changes, the held requests and the run of invalid instants. A respawned detector
        rebuilds its windows from the topic's history and :meth:`restore` s the rest, so it goes on
        exactly even when a run of rejections or an excursion began before that history."""
        out: dict[str, Any] = {"invalid": int(self._invalid)}
        for cv, d in self.detectors.items():
            out[cv] = {
                "m": int(d.m),
                "pending": bool(d.retrain_pending),
                "cusum": self.cusums[cv].state() if cv in self.cusums else None,
                "located": bool(self._located[cv]),
                "cusum_pending": bool(self._cusum_pending[cv]),
                "held": self._held.get(cv),
            }
        return out

    def restore(self, state: Any) -> None:
        """Go on from a :meth:`state`; a malformed one raises :class:`SagtwinError` (nothing set)."""
        if not isinstance(state, dict):
            raise SagtwinError(f"detector state: expected a mapping, got {type(state).__name__}")
        parts = {}
        for cv in CV_NAMES:
            st = state.get(cv)
            if not isinstance(st, dict) or not isinstance(st.get("m"), int) or st["m"] < 0:
                raise SagtwinError(f"detector state: {cv}: expected a mapping with a counter m >= 0")
            if (st.get("cusum") is None) != (cv not in self.cusums):
                on = "on" if cv in self.cusums else "off"
                raise SagtwinError(f"detector state: {cv}: the CUSUM is {on} here, not in the state")
            held = st.get("held")
            if held is not None and not isinstance(held, str):
                raise SagtwinError(f"detector state: {cv}: held must be a reason or null")
            parts[cv] = st
        for cv, st in parts.items():
            self.detectors[cv].restore_counter(st["m"], bool(st.get("pending")))
            if cv in self.cusums:
                self.cusums[cv].restore(st["cusum"])
            self._located[cv] = bool(st.get("located"))
            self._cusum_pending[cv] = bool(st.get("cusum_pending"))
            if st.get("held"):
                self._held[cv] = st["held"]
            else:
                self._held.pop(cv, None)
        invalid = state.get("invalid", 0)
        self._invalid = int(invalid) if isinstance(invalid, int) and invalid >= 0 else 0

    # ---- the CUSUM and the window after the change ----------------------------------------------
    def located(self, cv: str) -> bool:
        """The CUSUM of ``cv`` has located a change whose excursion is still open."""
        return bool(self._located.get(cv, False))

    def _reset_cusum(self, cv: str) -> None:
        if cv in self.cusums and not self._cusum_pending[cv]:
            self.cusums[cv].reset()
            self._located[cv] = False

    def _update_cusum(self, cv: str, e: float, t_s: float | None) -> CusumVerdict | None:
        if cv not in self.cusums:
            return None
        cu = self.cusums[cv].update(e)
        self.cusum_status[cv] = cu
        if cu.since == 0:
            self._located[cv] = False  # the excursion closed: no change located any more
        elif cu.alarm and not self._located[cv]:
            self._located[cv] = True
            self.changes.append(
                {
                    "cv": cv,
                    "t_s": None if t_s is None else float(t_s),
                    "instants_since_change": int(cu.since),
                    "direction": int(cu.direction),
                    "statistic": round(float(cu.statistic), 3),
                    "h": round(float(cu.h), 3),
                }
            )
        return cu

    def _request(
        self, cv: str, k: int, st: DetectorVerdict, cu: CusumVerdict | None
    ) -> RetrainRequest | None:
        """The retrain request of ``cv`` at this instant, if one is due.

        Without a located change, Algorithm 1's request goes out at once on the last ``N_E``
        instants (the paper). While the CUSUM locates a change (its excursion that crossed ``h`` is
        still open), a request, the CUSUM's own or Algorithm 1's, waits until ``N_E`` instants have
        passed since the change point, so that the retraining window holds only the changed
        mill; a change that goes away before (the excursion closes) asks for nothing more.
        """
        located = cu is not None and self._located[cv] and not self._cusum_pending[cv]
        if located:
            assert cu is not None
            need = self.n_e[cv]
            if cu.since < need:
                return None
            sign = "+" if cu.direction > 0 else "-"
            where = f"the {need} instants after the change the CUSUM located {cu.since} instants ago"
            why = self._held.pop(cv, None)
            reason = (
                f"{why}; retraining on {where}"
                if why
                else f"CUSUM S{sign} {cu.statistic:.1f} > h {cu.h:.1f}: a lasting bias; retraining on {where}"
            )
            self._cusum_pending[cv] = True
            return RetrainRequest(cv, k, reason, need, st)
        if cv in self._held and not (cu is not None and self._located[cv]):
            if cu is not None:
                self._cusum_pending[cv] = True
            return RetrainRequest(cv, k, self._held.pop(cv), self.n_e[cv], st)
        return None

    def refused_now(self, cv: str) -> None:
        """The request of ``cv`` was refused at once (e.g. a job already scheduled): M = 0, the
        CUSUM restarts."""
        self.detectors[cv].reset()
        self._held.pop(cv, None)
        self._cusum_pending[cv] = False
        self._reset_cusum(cv)

    def outcome(self, accepted: bool) -> None:
        """A job's outcome applies: reset pending detectors and CUSUMs (all of them, window
        cleared, if the model was swapped)."""
        for cv, d in self.detectors.items():
            pending = d.retrain_pending or self._cusum_pending[cv]
            if pending or accepted:
                d.reset(clear_window=bool(accepted))
                self._held.pop(cv, None)
                self._cusum_pending[cv] = False
                self._reset_cusum(cv)


def load_detector_bank(
    tm: Any, dataset: str | os.PathLike[str], detector_config: str | None = None
) -> DetectorBank:
    """The detectors of a calibrated model: the references from its training data set, M_D and
    N_E from its metadata (``sagtwin calibrate``), the settings of ``config/detector.yaml``."""

    det_cfg, m_d, n_e = detector_setup(tm, detector_config or None)
    train, _ = load_dataset(dataset, tm.default_limits)
    refs = references(tm, train, int(det_cfg.horizon_step), list(det_cfg.explanatory), det_cfg.error_mode)
    return DetectorBank(refs, det_cfg, m_d, n_e, sensor_reference(det_cfg, train))


def sensor_reference(det_cfg: Any, train: Segment) -> SensorFaultReference | None:
    """The sensor-fault reference of the training data (``None`` with ``sensor_faults: false``)."""
    if not getattr(det_cfg, "sensor_faults", True):
        return None
    return SensorFaultReference.fit(np.column_stack([train.y, train.u]), train.epoch_s)
