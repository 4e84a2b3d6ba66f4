"""The whole chain beside a DCS: simulated mill -> OPC UA server (secure, 127.0.0.1) -> dcs_bridge ->
the twin graph in tracking mode -> forecasts and detector states, all recorded and read back."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import yaml

from sagtwin_ros import scenarios as sc
from sagtwin_ros.graph_report import read_bag
from sagtwin_ros.opcua.server import DcsSimulator
from sagtwin_ros.plant import load_plant

USER = "operator"
PASSWORD = "chain-test-password"
RATE = 100.0  # plant s per wall s: a 5-s row every 50 ms (at 150 x, beside the chaos test on a
# 2-core machine, the graph once kept 47 one-step errors of the 201 instants)
DAYS = 0.07  # 1.7 h of plant time: 201 instants, > the 120-instant warm-up of the forecasts


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture(scope="module")
def model(small_model, small_dataset):
    sc.run_calibrate(small_model, small_dataset, progress=False)
    return small_model, small_dataset


def test_dcs_simulator_bridge_and_twin_graph(model, tmp_path):
    model_dir, dataset = model
    rows = load_plant().simulate(days=DAYS, seed=5)
    state = tmp_path / "state"
    (tmp_path / "password").write_text(PASSWORD + "\n")
    port = _free_port()
    # the simulator trusts the bridge's client certificate (generated here first, as
    # `sagtwin dcs-sim --trust .sagtwin/dcs-bridge/pki/client_cert.der` would in a real set-up)
    from sagtwin_ros.opcua.certs import ensure_client_certificate

    bridge_cert = ensure_client_certificate(tmp_path / "client_pki").cert
    sim = DcsSimulator(
        rows.epoch_s,
        rows.columns,
        rows.logged,
        port=port,
        rate=RATE,
        state_dir=state,
        username=USER,
        password=PASSWORD,
        trust=[bridge_cert],
    )
    params = tmp_path / "bridge.yaml"
    proc = None
    lines: list[str] = []
    started = False
    try:
        # the server certificate exists before the server runs, so the bridge can pin it
        from sagtwin_ros.opcua.certs import ensure_server_certificate

        ensure_server_certificate(state / "pki")
        params.write_text(
            yaml.safe_dump(
                {
                    "/**": {
                        "ros__parameters": {
                            "endpoint": f"opc.tcp://127.0.0.1:{port}",
                            "pki_dir": str(tmp_path / "client_pki"),
                            "server_certificate": str(sim.server_cert),
                            "username": USER,
                            "password_file": str(tmp_path / "password"),
                            "max_age_s": 15.0,
                            "reconnect_initial_s": 0.2,
                            "reconnect_max_s": 1.0,
                        }
                    }
                }
            )
        )
        cmd = [
            sys.executable, "-m", "sagtwin_ros", "launch", "--model", str(model_dir),
            "--dataset", str(dataset), "--bag-dir", str(tmp_path / "bags"),
            "measurements:=dcs_bridge", f"dcs_params:={params}",
        ]  # fmt: skip
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=os.environ.copy()
        )
        reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, "")), daemon=True)
        reader.start()
        # start the DCS once the twin is configured (its publishers exist), as a plant would
        # already be running: otherwise a slow start-up on a loaded machine misses the rows
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not all(
            any(f"recording /sag/{t} " in ln for ln in list(lines)) for t in ("detector/status", "forecast")
        ):
            time.sleep(0.2)
        sim.start()
        started = True
        last = int(np.flatnonzero(rows.logged)[-1])
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and not (sim.written_rows and sim.written_rows[-1] >= last):
            time.sleep(0.5)
        time.sleep(15.0)  # the last instants through the graph
    finally:
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # our own launcher: it stops its nodes
        if proc is not None:
            proc.wait(timeout=60)
        if started:
            sim.stop()
    out = "".join(lines)
    n_rows = len(sim.written_rows)  # the simulator starts at the row of the current plant time
    assert sim.written_rows[-1] >= last and n_rows >= 900, "the simulator did not serve its rows"
    bags = list((tmp_path / "bags").glob("*.mcap"))
    assert bags, out[-3000:]
    d = read_bag(bags[0])
    c = d["counts"]
    n_samples = c.get("/sag/process/sample", 0)
    assert n_samples >= 600, (n_samples, n_rows, out[-3000:])
    # the rows the server wrote after the bridge's first sample reached the measurement topic; at
    # 100 x real time a row lasts 50 ms, under the 100-ms OPC UA publishing interval, so a loaded
    # machine may coalesce a few (at real time every 5-s row is its own notification)
    first = min(d["measured"]) if d["measured"] else 0.0
    after = sum(1 for t in sim.written_times if t >= first - 30.0)
    assert n_samples >= 0.9 * after, (n_samples, after)
    n_inst = c.get("/sag/prediction_error", 0)
    # aggregated into 30-s instants: one per window the samples fall in from narx_plant's first one
    # (the bridge streams from its connection on; narx_plant joins when its model is loaded); the
    # last window may stay open
    t0 = float(d["errors"][:, 0].min())
    assert len(np.unique(d["errors"][:, 0])) == n_inst  # no instant twice
    windows = len(np.unique(np.floor(d["sample_t"][d["sample_t"] >= t0] / 30.0)))
    assert windows - 1 <= n_inst <= windows, (n_inst, windows)
    assert c["/sag/detector/status"] == 2 * n_inst  # the detector judged every instant
    assert c.get("/sag/forecast", 0) >= 20  # forecasts once the 120-instant history is there
    fc = np.array([y for _, y in d["forecasts"]])
    assert np.isfinite(fc).all()
    # the twin follows the real process: one-step errors small once it has history
    e = d["errors"][:, 1:3]
    e = e[np.isfinite(e).all(axis=1)]
    assert len(e) >= 60, (len(e), n_inst, dict(c))
    assert np.percentile(np.abs(e[:, 0]), 99) < 1.0 and np.percentile(np.abs(e[:, 1]), 99) < 3.0
    st = d["status"]["bearing_pressure_kpa"]
    assert st and st[-1][2] >= 31  # M_D from the calibrated model
    # the OPC UA password is in no log line of the launch and nowhere in the recorded bag
    assert PASSWORD not in out
    assert PASSWORD.encode() not in bags[0].read_bytes()
