"""The DCS simulator (``sagtwin dcs-sim``): the simulated mill served as OPC UA tags.

An asyncua server on ``opc.tcp://127.0.0.1:<port>`` (loopback only) replays the 5-s rows of
:func:`sagtwin_ros.plant.simulate.simulate` into the variables of :data:`SERVER_TAGS` at ``rate``
times real time, the way a DCS's OPC UA server exposes its tags:

- every row writes every tag once, with the row's time as the *source timestamp*; a NaN in the
  historian (sensor dropout) becomes a ``BadSensorFailure`` status; rows lost in a simulated
  communication outage are not written (the tags go stale);
- the plant clock (``clock="plant"``, the default) is the simulation time shifted so that the first
  row falls on the next 30-s boundary of the wall clock: at ``rate=1`` source timestamps are wall
  time, at ``rate>1`` they run ahead of it by the replay speed-up. ``clock="sim"`` keeps the
  simulation's own epoch (2026-01-01...), ``clock="update"`` stamps every write with the wall time
  of the write itself (latency benchmarks at any rate);
- the advisory tags (``SAG.Advisory.*``) are the only writable ones; the server rejects writes
  outside their bounds with ``BadOutOfRange`` and every other write with ``BadUserAccessDenied``.

Security (:mod:`sagtwin_ros.opcua.security`), as a real DCS's OPC UA server should have it:

- the only endpoint is Basic256Sha256 / SignAndEncrypt, and whatever endpoints are advertised, a
  session is only ever created on a Basic256Sha256 / SignAndEncrypt secure channel: any other
  channel may only ask for the endpoints (discovery);
- the client certificate of that channel must be in the trust list ``state_dir/pki/trusted/``
  (re-read at every connection; ``--trust FILE`` copies a certificate there); a refused one is
  saved to ``state_dir/pki/rejected/`` and the log says how to trust it;
- sessions need the user name and password; anonymous login is refused. Without a password file,
  a random password is generated into ``state_dir/password`` (mode 0600) and only its path is
  printed. Failed logins are delayed (``login_delay_s``, doubling per failure) and a client (peer
  host + user name) is locked out for ``lockout_s`` after ``max_login_failures`` failures;
- the server certificate is generated into ``state_dir/pki/`` on the first start.

``insecure=True`` (tests of the bridge's refusal only; no CLI option) offers only an unsecured
endpoint and switches the gate off; ``advertise_insecure=True`` (tests of the gate) also
advertises None and Basic256Sha256/Sign endpoints while the gate stays on.

State directory layout: ``password``, ``pki/server_cert.der``, ``pki/server_key.pem``,
``pki/trusted/``, ``pki/rejected/``.

Fault injection for tests: :meth:`DcsSimulator.set_fault` (``"bad"`` status, ``"freeze"``).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import secrets
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.opcua.certs import SERVER_URI, ensure_server_certificate
from sagtwin_ros.opcua.security import (
    GatePolicy,
    LoginThrottle,
    PasswordUserManager,
    TrustList,
    describe_certificate,
    guarded_server_class,
    load_certificate_der,
)

HOST = "127.0.0.1"
NAMESPACE_URI = "urn:sagtwin:dcs-sim:mill"  #: namespace of the mill tags (index 2)
DEFAULT_PORT = 4840
DEFAULT_USER = "operator"
DEFAULT_LOGIN_FAILURES = 5  #: failed logins in a row that lock a client out
DEFAULT_LOCKOUT_S = 300.0  #: lockout, s
DEFAULT_LOGIN_DELAY_S = 0.5  #: delay of the first failed login, s (doubles per failure, max 3 s)
_log = logging.getLogger("sagtwin.dcs_sim")


@dataclass(frozen=True)
class ServerTag:
    """One simulator variable: ``SAG.<name>``; DCS value = historian value * ``scale``."""

    name: str  #: e.g. "MotorPower.PV" (NodeId ``ns=2;s=SAG.MotorPower.PV``)
    column: str | None  #: historian column (None: advisory tag, written by clients)
    unit: str
    scale: float = 1.0
    kind: str = "double"  #: "double" or "bool"
    bounds: tuple[float, float] | None = None  #: writable advisory tags only

    @property
    def node_id(self) -> str:
        return f"ns=2;s=SAG.{self.name}"


#: the simulator's address space (config/dcs_tags.yaml maps it)
SERVER_TAGS: tuple[ServerTag, ...] = (
    ServerTag("BearingPressure.PV", "bearing_pressure_kpa", "kPa"),
    ServerTag("MotorPower.PV", "motor_power_kw", "MW", 0.001),
    ServerTag("Feed.PV", "feed_tph", "t/h"),
    ServerTag("Solids.PV", "solids_pct", "%"),
    ServerTag("Speed.PV", "speed_rpm", "rpm"),
    ServerTag("Feed.SP", "feed_sp_tph", "t/h"),
    ServerTag("Solids.SP", "solids_sp_pct", "%"),
    ServerTag("Speed.SP", "speed_sp_rpm", "rpm"),
    ServerTag("Expert.Online", "expert_online", "", kind="bool"),
    ServerTag("Mill.Running", "mill_running", "", kind="bool"),
    ServerTag("BearingPressure.HiLimit", "bp_limit_kpa", "kPa"),
    ServerTag("MotorPower.HiLimit", "power_limit_kw", "MW", 0.001),
    ServerTag("Advisory.BearingPressureForecast", None, "kPa", bounds=(0.0, 10000.0)),
    ServerTag("Advisory.MotorPowerForecast", None, "MW", bounds=(0.0, 30.0)),
    ServerTag("Advisory.BearingPressureLimit", None, "kPa", bounds=(5000.0, 7500.0)),
    ServerTag("Advisory.MotorPowerLimit", None, "MW", bounds=(15.0, 22.0)),
)
TAGS_BY_NAME: dict[str, ServerTag] = {t.name: t for t in SERVER_TAGS}
_CLOCKS = ("plant", "sim", "update")


def _utc(t_s: float) -> datetime:
    return datetime.fromtimestamp(t_s, tz=UTC)


def read_password_file(path: str | os.PathLike[str]) -> str:
    """The first line of a password file (one-line errors; the password itself is never shown)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise SagtwinError(f"{p}: cannot read the password file: {exc.strerror}") from None
    pw = text.splitlines()[0].strip() if text.strip() else ""
    if not pw:
        raise SagtwinError(f"{p}: the password file is empty")
    return pw


class DcsSimulator:
    """The DCS simulator. Use :meth:`start`/:meth:`stop` (own thread) or ``await serve(stop)``.

    Args:
        epoch_s, columns, logged: the simulated rows (:class:`~sagtwin_ros.plant.simulate.SimulationResult`).
        port: TCP port on 127.0.0.1 (0 picks a free one; see :attr:`port` after start).
        rate: replay speed, simulated seconds per wall second (1 = real time).
        state_dir: where the server certificate (and a generated password) live.
        username, password: the one account; ``password=None`` generates one into ``state_dir``.
        clock: source-timestamp clock, ``"plant"`` | ``"sim"`` | ``"update"`` (see the module doc).
        trust: client certificate files to add to the trust list ``state_dir/pki/trusted/``.
        max_login_failures, lockout_s, login_delay_s: password-guessing throttle (module doc).
        insecure: offer only an unsecured endpoint, gate off (tests of the bridge's refusal only).
        advertise_insecure: advertise None and Sign endpoints too, gate on (tests of the gate only).
    """

    def __init__(
        self,
        epoch_s: np.ndarray,
        columns: Mapping[str, np.ndarray],
        logged: np.ndarray | None = None,
        *,
        port: int = DEFAULT_PORT,
        rate: float = 1.0,
        state_dir: str | os.PathLike[str] = ".sagtwin/dcs-sim",
        username: str = DEFAULT_USER,
        password: str | None = None,
        clock: str = "plant",
        trust: Sequence[str | os.PathLike[str]] = (),
        max_login_failures: int = DEFAULT_LOGIN_FAILURES,
        lockout_s: float = DEFAULT_LOCKOUT_S,
        login_delay_s: float = DEFAULT_LOGIN_DELAY_S,
        insecure: bool = False,
        advertise_insecure: bool = False,
    ) -> None:
        if not (rate > 0 and math.isfinite(rate)):
            raise SagtwinError(f"dcs-sim: --rate must be > 0, got {rate}")
        if clock not in _CLOCKS:
            raise SagtwinError(f"dcs-sim: clock must be one of {list(_CLOCKS)}, got {clock!r}")
        if not (0 <= int(port) <= 65535):
            raise SagtwinError(f"dcs-sim: --port must be in 0..65535, got {port}")
        if not username:
            raise SagtwinError("dcs-sim: the user name must not be empty")
        self.epoch_s = np.asarray(epoch_s, dtype=float)
        if self.epoch_s.size == 0:
            raise SagtwinError("dcs-sim: no simulated rows to serve")
        self.columns = {k: np.asarray(v, dtype=float) for k, v in columns.items()}
        self.logged = np.ones(self.epoch_s.size, bool) if logged is None else np.asarray(logged, bool)
        self.port = int(port)
        self.rate = float(rate)
        self.state_dir = Path(state_dir)
        self.username = username
        self.password = password if password is not None else self._generated_password()
        self.clock = clock
        self.insecure = bool(insecure)
        self.advertise_insecure = bool(advertise_insecure)
        self.throttle = LoginThrottle(max_login_failures, lockout_s, login_delay_s)
        self.trust_list = TrustList(self.state_dir / "pki" / "trusted", self.state_dir / "pki" / "rejected")
        self.trusted_added = [self.trust_list.add(f) for f in trust]
        self.user_manager = PasswordUserManager(self.username, self.password, self.throttle)
        self.faults: dict[str, str] = {}
        self.row = 0  #: index of the next row to write
        self.rows_written = 0
        self.written_times: list[float] = []  #: source timestamp (epoch s) of every written row
        self.written_rows: list[int] = []  #: row index of every written row
        self.accepted_writes: list[tuple[str, float]] = []  #: (tag name, value) written by clients
        self._shift: float | None = None  # plant time = sim epoch + shift
        self._wall0 = 0.0
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop: asyncio.Event | None = None
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._server: Any = None
        self._nodes: dict[str, Any] = {}

    # ------------------------------------------------------------------ set-up
    def _generated_password(self) -> str:
        path = self.state_dir / "password"
        if path.is_file():
            return read_password_file(path)
        self.state_dir.mkdir(parents=True, exist_ok=True)
        pw = secrets.token_urlsafe(18)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(pw + "\n")
        print(f"dcs-sim: generated a password for user {self.username!r} in {path}", file=sys.stderr)
        return pw

    @property
    def endpoint(self) -> str:
        return f"opc.tcp://{HOST}:{self.port}"

    @property
    def server_cert(self) -> Path:
        return self.state_dir / "pki" / "server_cert.der"

    async def _build(self) -> None:
        from asyncua import Server, ua
        from asyncua.common.callback import CallbackType

        pki = ensure_server_certificate(self.state_dir / "pki")
        if self.insecure:
            server = Server(user_manager=self.user_manager)
        else:
            server = guarded_server_class()(user_manager=self.user_manager)
            server.gate = GatePolicy(trust=self.trust_list, throttle=self.throttle)
        await server.init()
        server.set_endpoint(f"opc.tcp://{HOST}:{self.port}/")
        server.set_server_name("sagtwin DCS simulator")
        await server.set_application_uri(SERVER_URI)
        if self.insecure:
            server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
        elif self.advertise_insecure:
            server.set_security_policy(
                [
                    ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
                    ua.SecurityPolicyType.Basic256Sha256_Sign,
                    ua.SecurityPolicyType.NoSecurity,
                ]
            )
        else:
            server.set_security_policy([ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt])
        if not self.insecure:
            # time range, application URI, key usage and client role of the CreateSession certificate
            from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

            opts = CertificateValidatorOptions
            server.set_certificate_validator(CertificateValidator(opts.EXT_VALIDATION | opts.PEER_CLIENT))
        server.set_identity_tokens([ua.UserNameIdentityToken])
        await server.load_certificate(str(pki.cert))
        await server.load_private_key(str(pki.key))
        idx = await server.register_namespace(NAMESPACE_URI)
        if idx != 2:
            raise SagtwinError(f"dcs-sim: namespace index is {idx}, expected 2")
        mill = await server.nodes.objects.add_object(ua.NodeId("SAG", idx), ua.QualifiedName("SAG_Mill", idx))
        first = {t.column: self._dcs_value(t, 0) for t in SERVER_TAGS if t.column}
        for t in SERVER_TAGS:
            nid = ua.NodeId(f"SAG.{t.name}", idx)
            if t.kind == "bool":
                init = ua.Variant(bool(first.get(t.column) or False), ua.VariantType.Boolean)
            elif t.column is None:
                init = ua.Variant(_advisory_initial(t, first), ua.VariantType.Double)
            else:
                v = first.get(t.column)
                init = ua.Variant(
                    0.0 if v is None or not math.isfinite(v) else float(v), ua.VariantType.Double
                )
            var = await mill.add_variable(nid, ua.QualifiedName(t.name, idx), init)
            if t.unit:
                await var.write_attribute(
                    ua.AttributeIds.Description, ua.DataValue(ua.Variant(ua.LocalizedText(t.unit)))
                )
            await var.set_writable(t.bounds is not None)
            self._nodes[t.name] = var
            if t.column is not None:
                # no measurement until the replay writes its first row (the initial value only fixes
                # the data type): a client must not take it for a sample of the current time
                await server.write_attribute_value(
                    var.nodeid,
                    ua.DataValue(
                        ua.Variant(None, ua.VariantType.Null),
                        StatusCode_=ua.StatusCode(ua.StatusCodes.BadWaitingForInitialData),
                        ServerTimestamp=datetime.now(UTC),
                    ),
                )
        server.subscribe_server_callback(CallbackType.PreWrite, self._pre_write)
        server.subscribe_server_callback(CallbackType.PostWrite, self._post_write)
        self._by_nodeid = {var.nodeid: TAGS_BY_NAME[name] for name, var in self._nodes.items()}
        self._server = server

    def _dcs_value(self, t: ServerTag, k: int) -> float | None:
        col = self.columns.get(t.column or "")
        if col is None:
            return None
        v = float(col[k])
        return v * t.scale if math.isfinite(v) else math.nan

    # ------------------------------------------------------------------ client writes
    def _pre_write(self, event: Any, _dispatcher: Any) -> None:
        from asyncua import ua
        from asyncua.common.utils import ServiceError

        if not event.is_external:
            return
        for wv in event.request_params.NodesToWrite:
            tag = self._by_nodeid.get(wv.NodeId)
            if tag is None or tag.bounds is None or wv.AttributeId != ua.AttributeIds.Value:
                continue  # the access level makes the server refuse it (BadUserAccessDenied)
            value = wv.Value.Value.Value if wv.Value is not None and wv.Value.Value is not None else None
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            lo, hi = tag.bounds
            if not ok or not (lo <= float(value) <= hi):
                _log.warning(
                    "dcs-sim: rejected write %s = %r (bounds [%g, %g] %s)", tag.name, value, lo, hi, tag.unit
                )
                raise ServiceError(ua.StatusCodes.BadOutOfRange)

    def _post_write(self, event: Any, _dispatcher: Any) -> None:
        if not event.is_external:
            return
        for wv, res in zip(event.request_params.NodesToWrite, event.response_params or []):
            tag = self._by_nodeid.get(wv.NodeId)
            if tag is not None and res.is_good():
                self.accepted_writes.append((tag.name, float(wv.Value.Value.Value)))

    # ------------------------------------------------------------------ the replay
    def _source_time(self, k: int) -> float:
        if self.clock == "update":
            return time.time()
        assert self._shift is not None
        return float(self.epoch_s[k]) + self._shift

    def _wall_time(self, k: int) -> float:
        assert self._shift is not None
        return self._wall0 + (float(self.epoch_s[k]) - float(self.epoch_s[0])) / self.rate

    def _anchor(self) -> None:
        """Fix the schedule once (a restarted server keeps it: the mill ran on while it was down)."""
        if self._shift is not None:
            return
        now = time.time()
        e0 = float(self.epoch_s[0])
        if self.clock == "sim":
            self._shift = 0.0
            self._wall0 = now
            return
        # next wall-clock time with the same phase modulo 30 s as the first row
        phase = e0 % 30.0
        t0 = math.floor((now - phase) / 30.0) * 30.0 + phase
        if t0 < now:
            t0 += 30.0
        self._shift = t0 - e0
        self._wall0 = t0 if self.rate == 1.0 and self.clock == "plant" else now

    async def _write_row(self, k: int) -> None:
        from asyncua import ua

        ts = _utc(self._source_time(k))
        now = datetime.now(UTC)
        for t in SERVER_TAGS:
            if t.column is None or t.column not in self.columns:
                continue
            fault = self.faults.get(t.name)
            if fault == "freeze":
                continue
            v = self._dcs_value(t, k)
            assert v is not None
            if fault == "bad" or not math.isfinite(v):
                dv = ua.DataValue(
                    ua.Variant(None, ua.VariantType.Null),
                    StatusCode_=ua.StatusCode(ua.StatusCodes.BadSensorFailure),
                    SourceTimestamp=ts,
                    ServerTimestamp=now,
                )
            else:
                variant = (
                    ua.Variant(bool(v >= 0.5), ua.VariantType.Boolean)
                    if t.kind == "bool"
                    else ua.Variant(float(v), ua.VariantType.Double)
                )
                dv = ua.DataValue(variant, SourceTimestamp=ts, ServerTimestamp=now)
            await self._server.write_attribute_value(self._nodes[t.name].nodeid, dv)
        self.rows_written += 1
        self.written_times.append(ts.timestamp())
        self.written_rows.append(k)

    async def _replay(self, stop: asyncio.Event) -> None:
        n = self.epoch_s.size
        # skip the rows whose time passed while the server was down
        now = time.time()
        while self.row < n - 1 and self._wall_time(self.row + 1) <= now:
            self.row += 1
        while not stop.is_set():
            if self.row >= n:
                _log.warning("dcs-sim: end of the simulated rows; holding the last values")
                await stop.wait()
                return
            delay = self._wall_time(self.row) - time.time()
            if delay > 0:
                try:
                    await asyncio.wait_for(stop.wait(), timeout=delay)
                    return
                except TimeoutError:
                    pass
            if self.logged[self.row]:
                await self._write_row(self.row)
            self.row += 1

    async def serve(self, stop: asyncio.Event) -> None:
        """Run the server until ``stop`` is set (in the current event loop)."""
        await self._build()
        try:
            await self._server.start()
        except OSError as exc:
            raise SagtwinError(
                f"dcs-sim: cannot listen on {HOST}:{self.port}: {exc.strerror or exc}"
            ) from None
        if self.port == 0:
            self.port = int(self._server.bserver.port)
        # the schedule starts once the server listens (building it can take seconds on a loaded
        # machine, which skipped the first rows as if the server had been down)
        self._anchor()
        self._started.set()
        try:
            await self._replay(stop)
        finally:
            await self._server.stop()
            self._server = None

    # ------------------------------------------------------------------ thread API
    def start(self, timeout: float = 30.0) -> DcsSimulator:
        """Start serving on a background thread; returns when the server listens."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._started.clear()
        self._error = None

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            self._stop = asyncio.Event()
            try:
                loop.run_until_complete(self.serve(self._stop))
            except BaseException as exc:  # noqa: BLE001 - handed to the starting thread
                self._error = exc
                self._started.set()
            finally:
                loop.close()

        self._thread = threading.Thread(target=run, name="dcs-sim", daemon=True)
        self._thread.start()
        if not self._started.wait(timeout):
            raise SagtwinError(f"dcs-sim: the server did not start within {timeout:g} s")
        if self._error is not None:
            raise self._error
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the server (clients see the connection drop); :meth:`start` resumes the replay."""
        if self._thread is None:
            return
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)
        self._thread = None

    def set_fault(self, tag: str, fault: str | None) -> None:
        """Inject a fault on a tag: ``"bad"`` (BadSensorFailure status), ``"freeze"`` (no more
        updates: the source timestamp ages) or None (clear)."""
        if tag not in TAGS_BY_NAME:
            raise KeyError(tag)
        if fault is None:
            self.faults.pop(tag, None)
        elif fault in ("bad", "freeze"):
            self.faults[tag] = fault
        else:
            raise ValueError(f"unknown fault {fault!r}")

    def inject(self, tag: str, value: Any) -> None:
        """Write ``value``, an ``asyncua.ua.DataValue``, to a tag as it is: any variant type,
        status code and timestamps (fault injection, e.g. a NaN, a string, a timestamp stepping
        back). A variant of another type than the tag's re-types the tag (its DataType attribute),
        as a reconfigured DCS tag would; inject a Double again before the replay goes on. Freeze
        the tag first (:meth:`set_fault`) so that the replay does not overwrite it."""
        from asyncua import ua

        if tag not in TAGS_BY_NAME:
            raise KeyError(tag)
        if self._loop is None or self._server is None:
            raise RuntimeError("the simulator is not running")

        async def put() -> None:
            node = self._nodes[tag]
            vtype = value.Value.VariantType if value.Value is not None else ua.VariantType.Null
            if (await node.read_data_type()) != ua.NodeId(vtype.value, 0):
                await self._server.write_attribute_value(
                    node.nodeid,
                    ua.DataValue(ua.Variant(ua.NodeId(vtype.value, 0), ua.VariantType.NodeId)),
                    ua.AttributeIds.DataType,
                )
                # a Bad status makes the server null the value, which any type may then replace
                bad = ua.StatusCode(ua.StatusCodes.BadConfigurationError)
                ts = value.SourceTimestamp
                null = ua.DataValue(
                    StatusCode_=bad, SourceTimestamp=ts, ServerTimestamp=value.ServerTimestamp
                )
                await self._server.write_attribute_value(node.nodeid, null)
            status = await self._server.write_attribute_value(node.nodeid, value)
            if status is not None and not status.is_good():
                raise ValueError(f"dcs-sim: injecting into {tag} failed: {status.name}")

        asyncio.run_coroutine_threadsafe(put(), self._loop).result(10.0)

    def read(self, tag: str) -> Any:
        """The current server-side value of a tag (``DataValue.Value.Value``), thread-safe."""
        if self._loop is None or self._server is None:
            raise RuntimeError("the simulator is not running")

        async def get() -> Any:
            dv = self._server.read_attribute_value(self._nodes[tag].nodeid)
            return dv.Value.Value if dv.Value is not None else None

        return asyncio.run_coroutine_threadsafe(get(), self._loop).result(10.0)


def _advisory_initial(t: ServerTag, first: Mapping[str | None, float | None]) -> float:
    src = {
        "Advisory.BearingPressureLimit": "bp_limit_kpa",
        "Advisory.MotorPowerLimit": "power_limit_kw",
    }.get(t.name)
    v = first.get(src) if src else None
    return float(v) if v is not None and math.isfinite(v) else 0.0


def simulator_from_simulation(days: float, seed: int, **kwargs: Any) -> DcsSimulator:
    """Simulate ``days`` of the default plant (config/plants/reference) and wrap it in a simulator."""
    from sagtwin_ros.plant import load_plant

    if not (days > 0):
        raise SagtwinError(f"dcs-sim: --days must be > 0, got {days}")
    res = load_plant().simulate(days=days, seed=seed, progress=False)
    return DcsSimulator(res.epoch_s, res.columns, res.logged, **kwargs)


# ---------------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``sagtwin dcs-sim``."""
    p.add_argument(
        "--port", type=int, default=DEFAULT_PORT, help=f"TCP port on {HOST} (default {DEFAULT_PORT})"
    )
    p.add_argument("--rate", type=float, default=1.0, help="replay speed, x real time (default 1)")
    p.add_argument("--days", type=float, default=1.0, help="simulated days to serve (default 1)")
    p.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    p.add_argument(
        "--state-dir",
        default=".sagtwin/dcs-sim",
        help="password, server certificate and client trust list (pki/trusted/, pki/rejected/) "
        "(default .sagtwin/dcs-sim)",
    )
    p.add_argument(
        "--user", default=DEFAULT_USER, help=f"the user name clients log in with (default {DEFAULT_USER})"
    )
    p.add_argument(
        "--password-file",
        default=None,
        help="file whose first line is the password (default: generated into STATE_DIR/password)",
    )
    p.add_argument(
        "--trust",
        action="append",
        default=[],
        metavar="CERT",
        help="trust this client certificate (DER or PEM): copied into STATE_DIR/pki/trusted/, so once is "
        "enough; repeatable. E.g. the bridge's: --trust .sagtwin/dcs-bridge/pki/client_cert.der",
    )
    p.add_argument(
        "--login-failures",
        type=int,
        default=DEFAULT_LOGIN_FAILURES,
        metavar="N",
        help=f"failed logins in a row that lock a client (host + user) out "
        f"(default {DEFAULT_LOGIN_FAILURES})",
    )
    p.add_argument(
        "--lockout",
        type=float,
        default=DEFAULT_LOCKOUT_S,
        metavar="S",
        help=f"how long a locked-out client is refused, even with the right password, s "
        f"(default {DEFAULT_LOCKOUT_S:g})",
    )
    p.add_argument(
        "--login-delay",
        type=float,
        default=DEFAULT_LOGIN_DELAY_S,
        metavar="S",
        help=f"answer delay of a failed login, s; doubles with every further failure, at most 3 s "
        f"(default {DEFAULT_LOGIN_DELAY_S:g})",
    )
    p.add_argument(
        "--clock",
        choices=_CLOCKS,
        default="plant",
        help="source timestamps: plant (wall-anchored simulation time), sim (simulation epoch), "
        "update (wall time of each write)",
    )


def run_dcs_sim(
    port: int = DEFAULT_PORT,
    rate: float = 1.0,
    days: float = 1.0,
    seed: int = 0,
    state_dir: str | os.PathLike[str] = ".sagtwin/dcs-sim",
    user: str = DEFAULT_USER,
    password_file: str | os.PathLike[str] | None = None,
    clock: str = "plant",
    *,
    trust: Sequence[str | os.PathLike[str]] = (),
    login_failures: int = DEFAULT_LOGIN_FAILURES,
    lockout: float = DEFAULT_LOCKOUT_S,
    login_delay: float = DEFAULT_LOGIN_DELAY_S,
) -> int:
    """``sagtwin dcs-sim``: serve the simulated mill until Ctrl-C/SIGTERM. Returns the exit status."""
    import signal

    password = read_password_file(password_file) if password_file else None
    for f in trust:  # a bad --trust file fails before the simulation runs
        load_certificate_der(f)
    LoginThrottle(login_failures, lockout, login_delay)  # likewise the throttle settings
    sim = simulator_from_simulation(
        days,
        seed,
        port=port,
        rate=rate,
        state_dir=state_dir,
        username=user,
        password=password,
        clock=clock,
        trust=trust,
        max_login_failures=login_failures,
        lockout_s=lockout,
        login_delay_s=login_delay,
    )

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        task = asyncio.create_task(sim.serve(stop))
        while not sim._started.is_set() and not task.done():
            await asyncio.sleep(0.05)
        if not task.done():
            print(
                f"dcs-sim: serving {sim.epoch_s.size} rows at {rate:g}x on {sim.endpoint} "
                f"(Basic256Sha256/SignAndEncrypt, user {user!r}, server certificate {sim.server_cert})",
                file=sys.stderr,
            )
            for f in sim.trusted_added:
                print(f"dcs-sim: trusted {describe_certificate(f.read_bytes())} ({f})", file=sys.stderr)
            n = len(sim.trust_list.thumbprints())
            print(
                f"dcs-sim: {n} trusted client certificate(s) in {sim.trust_list.directory}"
                + ("" if n else ": every client is refused until its certificate is trusted (--trust CERT)"),
                file=sys.stderr,
            )
        await task

    logging.basicConfig(level=logging.WARNING, format="%(message)s")
    logging.getLogger("asyncua").setLevel(logging.ERROR)
    # its ServiceFault lines repeat the gate's own refusal lines
    logging.getLogger("asyncua.server.uaprocessor").setLevel(logging.CRITICAL)
    asyncio.run(main())
    return 0


def run_from_args(a: argparse.Namespace) -> int:
    """Run ``sagtwin dcs-sim`` with the options of :func:`add_arguments`."""
    return run_dcs_sim(
        a.port,
        a.rate,
        a.days,
        a.seed,
        a.state_dir,
        a.user,
        a.password_file,
        a.clock,
        trust=a.trust,
        login_failures=a.login_failures,
        lockout=a.lockout,
        login_delay=a.login_delay,
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sagtwin_ros.opcua.server`` (same options as ``sagtwin dcs-sim``)."""
    p = argparse.ArgumentParser(
        prog="sagtwin dcs-sim", description="Serve the simulated SAG mill over OPC UA."
    )
    add_arguments(p)
    a = p.parse_args(argv)
    try:
        return run_from_args(a)
    except SagtwinError as exc:
        print(f"sagtwin dcs-sim: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
