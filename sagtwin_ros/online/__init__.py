"""The online loop: the twin beside a measured process, one instant at a time (ROS-free).

The ROS graph's tracking mode is a set of thin nodes over these modules, and the batched runs of
the experiments (scenarios, calibration, soaks) call the same parts. One measured instant ``k``
flows top to bottom::

    samples --instants.InstantBuilder--> instant k --instants.Qualifier--> qualifies?
    instant k --operating_state.OperatingState--> validity ("" or feed_deficit, upset_recovery)
    instant k --tracker.MillModelTracker--> error of k (horizon 1, error_mode)
                                        \\--> N-step forecast of k+1 .. k+N (Eq. 1)
    error of k --detection.DetectorBank--> M, p-values --(M > M_D)--> RetrainRequest(k)
    RetrainRequest(k) --tracker.schedule--> RetrainJob: retrain.retrain_narx on instants <= k,
                                             outcome at k + 1 + swap_delay (the model swap)
    instant k --control.ExpertTracker / RegulatoryTracker--> the expert's and the loops' view

:mod:`~sagtwin_ros.online.run` drives the loop (:func:`run_tracking` instant by instant, as the
graph does; :func:`track` batched over a prepared segment);
:mod:`~sagtwin_ros.online.prediction_errors` computes a segment's errors at once;
:mod:`~sagtwin_ros.online.simulation` splits the closed loop into the three hops of the graph's
simulation mode.

Determinism: every decision is tied to instants, never to wall time, so a graph run at any speed
gives the numbers of :func:`run_tracking`. Units: times in s since 1970 UTC, CVs kPa / kW, MVs
t/h / % / rpm, errors percent (:mod:`sagtwin_ros.signals`).
"""

from __future__ import annotations

from sagtwin_ros.online.control import ExpertTracker, RegulatoryTracker
from sagtwin_ros.online.detection import (
    DETECTOR_FILE,
    DetectorBank,
    RetrainRequest,
    detector_setup,
    dropped_explanatory,
    explanatory_names,
    load_detector_bank,
    model_detector_config,
    references,
)
from sagtwin_ros.online.instants import (
    NO_FORECAST,
    Instant,
    InstantBuilder,
    Qualifier,
    RecentInstants,
    SampleVerdict,
    instants_from_segment,
    instants_from_stream,
    model_instant_s,
)
from sagtwin_ros.online.operating_state import VALIDITY, OperatingState, StateVerdict
from sagtwin_ros.online.prediction_errors import ErrorStream, error_stream, explanatory_values
from sagtwin_ros.online.retrain import (
    RETRAIN_ALPHA,
    RETRAIN_HOLDOUT,
    RETRAIN_MIN_HOLDOUT,
    RetrainResult,
    retrain_kwargs,
    retrain_narx,
)
from sagtwin_ros.online.run import TrackingResult, TrackingRun, event_dict, run_tracking, track
from sagtwin_ros.online.simulation import (
    ExpertHop,
    MillModelHop,
    RegulatoryHop,
    SimStart,
    free_run,
    run_hops,
    sim_start,
)
from sagtwin_ros.online.tracker import (
    MillModelTracker,
    RetrainJob,
    TrackStep,
    note_forecast_reason,
    step_note,
)

__all__ = [
    "VALIDITY",
    "OperatingState",
    "StateVerdict",
    "DETECTOR_FILE",
    "NO_FORECAST",
    "RETRAIN_ALPHA",
    "RETRAIN_HOLDOUT",
    "RETRAIN_MIN_HOLDOUT",
    "DetectorBank",
    "ErrorStream",
    "ExpertHop",
    "ExpertTracker",
    "Instant",
    "InstantBuilder",
    "MillModelHop",
    "MillModelTracker",
    "Qualifier",
    "RecentInstants",
    "RegulatoryHop",
    "RegulatoryTracker",
    "RetrainJob",
    "RetrainRequest",
    "RetrainResult",
    "SampleVerdict",
    "SimStart",
    "TrackStep",
    "TrackingResult",
    "TrackingRun",
    "load_detector_bank",
    "detector_setup",
    "dropped_explanatory",
    "error_stream",
    "event_dict",
    "explanatory_names",
    "explanatory_values",
    "free_run",
    "instants_from_segment",
    "instants_from_stream",
    "model_detector_config",
    "model_instant_s",
    "note_forecast_reason",
    "references",
    "retrain_kwargs",
    "retrain_narx",
    "run_hops",
    "run_tracking",
    "sim_start",
    "step_note",
    "track",
]
