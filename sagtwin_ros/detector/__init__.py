"""Automatic disturbance detection on the twin's prediction errors (paper section 2.3, Algorithm 1).

One :class:`DisturbanceDetector` watches the prediction errors of one CV (percent,
:func:`sagtwin_ros.signals.percent_error`) and their explanatory variables (the measured CV and the
MVs). Over the window of the last ``N_D`` valid instants it runs the paper's four two-sided tests
against the training errors T (correlation, pdf, variance, mean), counts consecutive rejections in
``M`` and asks for a retrain when ``M > M_D``. The parts, a module each:

- :mod:`~sagtwin_ros.detector.base`: the names, constants and input checks they share;
- :mod:`~sagtwin_ros.detector.reference`: the training reference T (:class:`TrainingReference`);
- :mod:`~sagtwin_ros.detector.disturbance`: the detector, its per-instant status and its runs;
- :mod:`~sagtwin_ros.detector.calibration`: ``M_D`` from nominal errors (:func:`calibrate`);
- :mod:`~sagtwin_ros.detector.config`: ``config/detector.yaml`` (:func:`load_detector_config`);
- :mod:`~sagtwin_ros.detector.cusum`: a CUSUM of the standardised errors beside Algorithm 1, which
  locates a lasting bias and its change point (the retraining window starts after it);
- :mod:`~sagtwin_ros.detector.sensor_faults`: sensor faults told from process changes (frozen,
  spike trains, noise level), which keep their instants out of the tests.

The KS law of the pdf test is in :mod:`sagtwin_ros.statistics`. How each test is computed, the
corrections for serially correlated errors, the significance and what was measured:
``docs/detector.md``. Nothing here imports ROS; the detector node, the experiments and the CLI call it.
"""

from __future__ import annotations

from sagtwin_ros.detector.base import (
    CONFIG_NAME,
    CORRELATION_REFERENCES,
    CV_PLACEHOLDER,
    MIN_REFERENCE_WINDOWS,
    MIN_TRAINING_SAMPLES,
    MIN_WINDOW,
    TESTS,
    VARIANCE_TESTS,
    constant_columns,
)
from sagtwin_ros.detector.calibration import (
    CalibrationResult,
    RunLengthTail,
    calibrate,
    run_length_tail,
    run_lengths,
)
from sagtwin_ros.detector.config import CALIBRATION_DATA, ERROR_MODES, DetectorConfig, load_detector_config
from sagtwin_ros.detector.disturbance import DetectorRun, DetectorVerdict, DisturbanceDetector
from sagtwin_ros.detector.reference import CorrelationWindows, TrainingReference
from sagtwin_ros.detector.sensor_faults import (
    FAULT_KINDS,
    SensorFault,
    SensorFaultCheck,
    SensorFaultConfig,
    SensorFaultReference,
)

__all__ = [
    "CALIBRATION_DATA",
    "CONFIG_NAME",
    "CORRELATION_REFERENCES",
    "CV_PLACEHOLDER",
    "ERROR_MODES",
    "FAULT_KINDS",
    "MIN_REFERENCE_WINDOWS",
    "MIN_TRAINING_SAMPLES",
    "MIN_WINDOW",
    "TESTS",
    "VARIANCE_TESTS",
    "CalibrationResult",
    "CorrelationWindows",
    "DetectorConfig",
    "DetectorRun",
    "DetectorVerdict",
    "DisturbanceDetector",
    "RunLengthTail",
    "SensorFault",
    "SensorFaultCheck",
    "SensorFaultConfig",
    "SensorFaultReference",
    "TrainingReference",
    "calibrate",
    "constant_columns",
    "load_detector_config",
    "run_length_tail",
    "run_lengths",
]
