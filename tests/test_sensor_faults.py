"""Sensor faults are classified, not learnt (issue 13 item 2): frozen values, spike trains and
noise-level changes of one instrument are flagged within 30 min (60 instants), a process change or
nominal data is not, and the detector bank keeps a suspected fault out of its tests and retraining."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sagtwin_ros import scenarios as sc
from sagtwin_ros.detector import load_detector_config
from sagtwin_ros.detector.sensor_faults import (
    MEASURED,
    SensorFaultCheck,
    SensorFaultConfig,
    SensorFaultReference,
)
from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.online.detection import DetectorBank, references, sensor_reference
from sagtwin_ros.signals import CV_NAMES
from sagtwin_ros.twin.dataset import load_dataset
from sagtwin_ros.twin.model_dir import load_model

WITHIN = 60  # instants: 30 min of 30-s instants


@pytest.fixture(scope="module")
def data(small_model, small_dataset):
    tm = load_model(small_model)
    train, test = load_dataset(small_dataset, tm.default_limits)
    ref = SensorFaultReference.fit(np.column_stack([train.y, train.u]), train.epoch_s)
    return tm, train, test, ref


def _rows(seg) -> np.ndarray:
    return np.column_stack([seg.y, seg.u])


def _first(ref: SensorFaultReference, x: np.ndarray, t: np.ndarray) -> dict[tuple[str, str], int]:
    """The first instant each (signal, kind) is suspected."""
    chk = SensorFaultCheck(ref)
    first: dict[tuple[str, str], int] = {}
    for i in range(len(t)):
        for f in chk.update(float(t[i]), x[i]):
            first.setdefault((f.signal, f.kind), i)
    return first


def _stretch(seg, n: int = 1200):
    """The longest gap-free stretch of ``seg`` (at most ``n`` instants)."""
    d = np.diff(seg.epoch_s)
    edges = np.concatenate([[0], np.flatnonzero(np.abs(d - np.median(d)) > 1e-6) + 1, [len(seg)]])
    i = int(np.argmax(np.diff(edges)))
    return seg.slice(int(edges[i]), min(int(edges[i + 1]), int(edges[i]) + n))


def test_the_reference_follows_the_data(data):
    _, train, _, ref = data
    s = {r.name: r for r in ref.signals}
    assert list(s) == list(MEASURED)
    for name in ("bearing_pressure_kpa", "motor_power_kw", "feed_tph"):
        assert s[name].moving and s[name].step_scale > 0 and s[name].noise_scale > 0
        lo, hi = s[name].noise_range
        assert 0 < lo < 1 < hi
    # a bearing-pressure step scale in kPa, a power one in kW: each signal's own unit and scale
    assert s["motor_power_kw"].step_scale > s["bearing_pressure_kpa"].step_scale
    # too little reference data: a one-line error that says how much is needed
    with pytest.raises(SagtwinError, match="need at least 240"):
        SensorFaultReference.fit(_rows(train)[:100], train.epoch_s[:100])
    with pytest.raises(SagtwinError, match="spike_z"):
        SensorFaultConfig(spike_z=-1.0)


def test_nominal_data_and_process_changes_are_not_sensor_faults(data):
    tm, _, test, ref = data
    assert _first(ref, _rows(test), test.epoch_s) == {}
    for name in ("ore_hardness_10", "liner_wear_1m"):  # the paper's disturbances of the CVs
        seg = sc.disturb(name, test, len(test) // 4)
        assert _first(ref, _rows(seg), seg.epoch_s) == {}, name
    # the mill itself changes: harder ore, the expert reacts (a fresh simulation)
    seg, _ = sc.physics_segment("physics_ore_hardness", 2.0, 0.5, 3, tm.default_limits)
    assert _first(ref, _rows(seg), seg.epoch_s) == {}


FAULTS = [
    (signal, kind)
    for signal in ("bearing_pressure_kpa", "motor_power_kw", "feed_tph", "solids_pct")
    for kind in ("frozen", "spikes", "noise")
    if kind == "frozen" or signal in ("bearing_pressure_kpa", "motor_power_kw")  # the MVs: frozen
]


@pytest.mark.parametrize(("signal", "kind"), FAULTS)
def test_each_fault_of_each_instrument_is_flagged_within_30_min(data, signal, kind):
    _, _, test, ref = data
    seg = _stretch(test)
    x, t = _rows(seg), seg.epoch_s
    n, j = len(t), MEASURED.index(signal)
    k0 = n // 2
    s = ref.signals[j]
    rng = np.random.default_rng(j)
    if kind == "frozen":
        x[k0:, j] = x[k0, j]
    elif kind == "spikes":  # every 10 instants, a reading 12 step scales off, back the next one
        for i in range(k0, n, 10):
            x[i, j] += 12.0 * s.step_scale * (1 if (i // 10) % 2 else -1)
    else:  # the transmitter's noise grows: 2 reference noise scales of extra white noise
        x[k0:, j] += rng.normal(0.0, 2.0 * s.noise_scale, n - k0)
    first = _first(ref, x, t)
    assert (signal, kind) in first, first
    assert 0 <= first[(signal, kind)] - k0 <= WITHIN, first
    assert all(k[0] == signal for k in first), first  # no other instrument is blamed
    assert all(i >= k0 for i in first.values()), first  # nothing before the fault


def test_a_fixed_speed_is_constant_never_frozen(data):
    _, train, test, _ = data
    xr, xt = _rows(train), _rows(_stretch(test))
    xr[:, 4] = 9.45  # a fixed-speed mill: the speed reading is the drive's constant
    xt[:, 4] = 9.45
    ref = SensorFaultReference.fit(xr, train.epoch_s)
    assert not ref.signals[4].moving
    assert _first(ref, xt, _stretch(test).epoch_s) == {}


def test_the_bank_keeps_a_suspected_fault_out_of_the_tests_and_of_retraining(data):
    tm, train, test, _ = data
    # Algorithm 1 and the CUSUM (its threshold given, as calibrate would store it)
    det_cfg = dataclasses.replace(load_detector_config(None), cusum_h=dict.fromkeys(CV_NAMES, 8.0))
    m_d, n_e = dict.fromkeys(CV_NAMES, 40), dict.fromkeys(CV_NAMES, 100)
    refs = references(tm, train, 1, list(det_cfg.explanatory), det_cfg.error_mode)
    seg = _stretch(test)
    y, u = seg.y.copy(), seg.u.copy()
    k0 = len(seg) // 3
    y[k0:, 0] = y[k0, 0]  # the pressure transmitter freezes
    bank = DetectorBank(refs, det_cfg, m_d, n_e, sensor_reference(det_cfg, train))
    off = DetectorBank(refs, det_cfg, m_d, n_e)  # the same without the check
    rng = np.random.default_rng(0)
    requests, skipped, faults = [], 0, set()
    for k in range(len(seg)):
        # the errors a frozen CV makes: biased from the freeze on, the detectors reject
        err = rng.normal(3.0 if k >= k0 else 0.0, 0.5, 2)
        statuses, req = bank.update(k, err, y[k], u[k], float(seg.epoch_s[k]))
        _, req_off = off.update(k, err, y[k], u[k], float(seg.epoch_s[k]))
        for b, r in ((bank, req), (off, req_off)):
            if r is not None:
                b.outcome(False)  # refused: the detectors go on
        if k > k0 + WITHIN:
            skipped += all(s.skipped for s in statuses)
            faults |= {(f.signal, f.kind) for f in bank.sensor_faults}
            assert req is None  # never a retrain on the frozen window
        requests.append(req_off is not None)
    assert any(requests[k0 + WITHIN + 1 :])  # without the check the frozen window asks for retrains
    assert ("bearing_pressure_kpa", "frozen") in faults
    assert skipped == len(seg) - k0 - WITHIN - 1 and bank.sensor_blocked >= skipped
    assert off.sensor_check is None and bank.sensor_check is not None
    # sensor_faults: false turns the check off
    assert sensor_reference(type(det_cfg)(**{**vars(det_cfg), "sensor_faults": False}), train) is None


@pytest.fixture(scope="module")
def plant_faults(small_model, small_dataset):
    """Issue 13 item 2: each fault injected in the simulated plant itself (``sensors.faults``, at the
    5-s samples, before the historian's 30-s medians), tracked in process as the graph does."""
    from sagtwin_ros.measurements import simulation_run
    from sagtwin_ros.online import MillModelTracker, instants_from_stream, load_detector_bank, run_tracking
    from sagtwin_ros.plant import load_plant
    from sagtwin_ros.scenarios import run_calibrate
    from sagtwin_ros.twin.model_dir import load_model

    run_calibrate(small_model, small_dataset, progress=False)
    tm = load_model(small_model)
    out = {}
    for sensor, kind, size in (
        ("bearing_pressure_kpa", "frozen", 0.0),
        ("motor_power_kw", "spikes", 0.05),
        ("bearing_pressure_kpa", "noise", 10.0),
    ):
        plant = load_plant()
        plant.cfg["sensors"]["faults"] = [{"sensor": sensor, "kind": kind, "start_h": 20.0, "size": size}]
        plant.cfg["events"]["stuck_sensor"]["per_day"] = 0.0  # only the injected fault
        stream, _ = simulation_run(30.0, 11, plant)
        bank = load_detector_bank(tm, small_dataset)
        tracker = MillModelTracker(tm, steps=5, error_mode=bank.cfg.error_mode, swap_delay=0)
        res = run_tracking(tracker, bank, instants_from_stream(stream, 0.0, 30.0))
        out[(sensor, kind)] = (float(stream.t_s[0]) + 20.0 * 3600.0, bank, res)
    return out


@pytest.mark.parametrize(
    ("sensor", "kind"),
    [("bearing_pressure_kpa", "frozen"), ("motor_power_kw", "spikes"), ("bearing_pressure_kpa", "noise")],
)
def test_a_fault_injected_in_the_plant_is_flagged_within_30_min_and_never_retrained_on(
    plant_faults, sensor, kind
):
    onset, bank, res = plant_faults[(sensor, kind)]
    first = {k: t - onset for k, t in bank.sensor_first.items()}
    assert f"{sensor} {kind}" in first and 0.0 <= first[f"{sensor} {kind}"] <= 1800.0, first
    # the failed instrument is the first one suspected (the expert's reactions to a noisy reading can
    # make another signal move more later: the small model's reference is 2.5 quiet days)
    after = {k: t for k, t in first.items() if t >= 0}
    assert min(after, key=after.get).split()[0] == sensor, first
    assert not [e for e in res.events if e["t_end_s"] >= onset], res.events


def test_plant_faults_are_checked():
    from sagtwin_ros.plant import load_plant

    plant = load_plant()
    plant.cfg["sensors"]["faults"] = [{"sensor": "thermometer", "kind": "frozen", "start_h": 1.0}]
    with pytest.raises(SagtwinError, match=r"faults\[0\]: needs sensor"):
        plant.simulate(days=0.05, seed=1)
    plant.cfg["sensors"]["faults"] = [{"sensor": "feed_tph", "kind": "spikes", "start_h": 0, "burst_s": 0}]
    with pytest.raises(SagtwinError, match="burst_s"):
        plant.simulate(days=0.05, seed=1)
    # the fault changes that instrument only, from its start on
    base = load_plant().simulate(days=0.2, seed=1)
    plant.cfg["sensors"]["faults"] = [{"sensor": "feed_tph", "kind": "frozen", "start_h": 2.0}]
    res = plant.simulate(days=0.2, seed=1)
    t_h = (res.epoch_s - res.epoch_s[0]) / 3600.0
    before, after = t_h < 2.0, t_h >= 2.0
    np.testing.assert_array_equal(res.columns["feed_tph"][before], base.columns["feed_tph"][before])
    assert np.unique(res.columns["feed_tph"][after]).size == 1  # frozen at its last reading
    power = "motor_power_kw"
    np.testing.assert_array_equal(res.columns[power][before], base.columns[power][before])
