"""The DCS bridge's OPC UA client (ROS-free): asyncua on its own asyncio thread.

:class:`DcsClient` connects to the DCS, reads the tags of a :class:`~sagtwin_ros.opcua.tag_map.DcsTagMap`
(subscriptions and/or polling), assembles them into :class:`Sample` objects and hands each one to a
callback (called on the client's thread). It writes advisory values to whitelisted tags on request.

Security (:class:`ClientConfig`):

- the default is Basic256Sha256 / SignAndEncrypt with an application certificate (generated into
  ``pki_dir`` when no certificate is given) and a user name + password;
- the server certificate is pinned with ``server_certificate`` (re-read and checked on every
  (re)connect); without it the certificate of the first connection is pinned for the life of the
  client (trust on first use, reported in :attr:`DcsClient.warnings`); a server with another
  certificate is refused (state ``"refused"``);
- a server that offers no matching secure endpoint, or a configured ``security_policy: None``, is
  refused unless ``allow_insecure`` is true; anonymous login is never attempted;
- the password is never logged or shown in ``repr``; asyncua's client request dumps (DEBUG, which
  would hold the user token) are held off (:meth:`DcsClient.start`).

Connection: on any failure (server down, network, session lost, detected by asyncua's 1-s
watchdog) the client reconnects with exponential backoff ``backoff_initial_s * 2**n`` capped at
``backoff_max_s``. A refusal (wrong credentials, untrusted certificate, insecure endpoint) is
retried on the same backoff, with :attr:`DcsClient.state` ``"refused"`` and the reason in
:attr:`ClientStats.last_error`.

Samples (:class:`SampleAssembler`): every value carries the OPC UA source timestamp. Values are
grouped by source-timestamp period (``sample_period_s`` of the tag map, e.g. the 5-s DCS scan);
a period's sample is emitted as soon as every live subscribed tag has reported in it (polled tags
contribute their latest value), or when a value of a later period arrives, or ``assembly_timeout_s``
after its first value. Per field:

- a Bad status code -> NaN and ``QUALITY_BAD``; Uncertain -> the value and ``QUALITY_UNCERTAIN``;
  a value that is no finite number once scaled (a null, a string, an array, a Boolean for a
  numeric field, NaN, Inf, 1e308 MW) -> NaN and ``QUALITY_BAD`` whatever its status;
- no source timestamp (null, or OPC UA's DateTime 0, 1601-01-01) -> the server timestamp, else the
  time of arrival;
- a source timestamp older than ``max_age_s`` -> NaN and ``QUALITY_STALE``. Age is measured
  against ``max(wall clock, newest source timestamp seen)``, so a frozen tag goes stale both at
  real time and when a simulator replays faster than real time;
- a mapped tag that never delivered a value -> NaN and ``QUALITY_BAD``; unmapped fields are NaN
  and do not affect the quality; a ``BadWaitingForInitialData`` value (the server has none yet)
  is no measurement and is skipped.

Timelines: a value older than its tag's previous one is late (dropped, counted in
``SampleAssembler.late_values``). A value whose source time jumps more than
``stamp_jump_periods`` sample periods ahead is held until ``stamp_confirm`` values continue it (a
real jump), else dropped as a bad stamp when the old timeline goes on
(``SampleAssembler.stamp_events``; :class:`~sagtwin_ros.stamps.JumpGuard`).
A restarted server (another ``ServerStatus.StartTime`` on reconnect) or a step back of a source
time by more than ``max_age_s`` starts a new timeline: the assembler resets,
:attr:`ClientStats.last_timeline_reset` and :attr:`DcsClient.events` say why, and samples resume
at once on the new timeline. :meth:`DcsClient.silent_for` is the time since the
last value change while connected (the node reports STALE past ``silence_timeout_s``).

The sample's quality is the worst field quality (numerically highest ``QUALITY_*``).

Writes (:meth:`DcsClient.write`): only tags with ``direction: write`` (the whitelist), only finite
values within the tag's ``[min, max]``; anything else is rejected with a logged reason and nothing
is sent. At most one write per tag and ``period_s``: a value within the period is not sent at once
(``throttled_writes``); the newest of them is written when the period ends (``deferred_writes``),
the others are dropped (``dropped_writes``).

Why one module of this size: the client is one asyncio state machine (connect, secure, subscribe
or poll, reconnect, write), whose methods share its loop and state; the sample assembly it feeds
is :mod:`sagtwin_ros.opcua.samples`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.opcua.certs import CLIENT_URI, ensure_client_certificate
from sagtwin_ros.opcua.samples import (
    QUALITY_BAD,
    QUALITY_STALE,
    QUALITY_UNCERTAIN,
    Sample,
    SampleAssembler,
    _iso,
    _raw_float,
    status_quality,
)
from sagtwin_ros.opcua.security import describe_certificate, load_certificate_der, strip_chain
from sagtwin_ros.opcua.tag_map import BOOL_FIELDS, DcsTagMap, Tag
from sagtwin_ros.stamps import CONFIRM, JUMP_PERIODS

_BAD_WAITING_FOR_INITIAL_DATA = 0x80320000  # StatusCodes.BadWaitingForInitialData


_POLICIES = ("Basic256Sha256", "None")


_MODES = ("SignAndEncrypt", "Sign", "None")


_log = logging.getLogger("sagtwin.dcs_bridge")


class ConnectionRefused(Exception):
    """The server (or our own policy) refused the connection: not fixed by retrying at once."""


@dataclass
class ClientConfig:
    """Settings of :class:`DcsClient` (the bridge node's parameters)."""

    endpoint: str = "opc.tcp://127.0.0.1:4840"
    security_policy: str = "Basic256Sha256"  #: Basic256Sha256 | None
    security_mode: str = "SignAndEncrypt"  #: SignAndEncrypt | Sign | None
    certificate: str = ""  #: client certificate (DER or PEM); "" -> generated into pki_dir
    private_key: str = ""  #: its private key (PEM)
    pki_dir: str = ""  #: where a missing client certificate is generated ("" -> ~/.sagtwin/pki)
    server_certificate: str = ""  #: pinned server certificate; "" -> trust the endpoint's
    username: str = ""
    password: str = field(default="", repr=False)
    allow_insecure: bool = False
    max_age_s: float = 30.0
    timeout_s: float = 4.0
    watchdog_s: float = 1.0
    backoff_initial_s: float = 0.5
    backoff_max_s: float = 30.0
    assembly_timeout_s: float = 2.0
    silence_timeout_s: float = 0.0  #: no value change this long while connected: silent, s (0: 6 periods)
    stamp_jump_periods: float = JUMP_PERIODS  #: a source time more sample periods ahead is held
    stamp_confirm: int = CONFIRM  #: values that must continue a held source time before it is taken

    def validate(self) -> None:
        """One-line :class:`SagtwinError` for every bad setting."""
        if not self.endpoint.startswith("opc.tcp://"):
            raise SagtwinError(f"endpoint: expected opc.tcp://host:port, got {self.endpoint!r}")
        if self.security_policy not in _POLICIES:
            raise SagtwinError(
                f"security_policy: expected one of {list(_POLICIES)}, got {self.security_policy!r}"
            )
        if self.security_mode not in _MODES:
            raise SagtwinError(f"security_mode: expected one of {list(_MODES)}, got {self.security_mode!r}")
        if (self.security_policy == "None") != (self.security_mode == "None"):
            raise SagtwinError(
                f"security_policy {self.security_policy} and security_mode {self.security_mode}: "
                "either both are None or neither is"
            )
        if self.security_policy == "None" and not self.allow_insecure:
            raise SagtwinError(
                "security_policy: None is an insecure connection; set allow_insecure: true to accept one"
            )
        if bool(self.certificate) != bool(self.private_key):
            raise SagtwinError("certificate and private_key: give both or neither")
        for name in ("certificate", "private_key", "server_certificate"):
            path = getattr(self, name)
            if path and not Path(path).is_file():
                raise SagtwinError(f"{name}: no such file: {path}")
        if not self.username:
            raise SagtwinError("username: required (anonymous login is not supported)")
        for name in ("max_age_s", "timeout_s", "watchdog_s", "backoff_initial_s", "backoff_max_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SagtwinError(f"{name}: must be a number > 0, got {v!r}")
        if self.backoff_max_s < self.backoff_initial_s:
            raise SagtwinError("backoff_max_s: must be >= backoff_initial_s")
        if not (self.assembly_timeout_s > 0):
            raise SagtwinError("assembly_timeout_s: must be > 0")
        jp = self.stamp_jump_periods
        if not (isinstance(jp, (int, float)) and math.isfinite(jp) and jp > 0):
            raise SagtwinError(f"stamp_jump_periods: must be a number of sample periods > 0, got {jp!r}")
        if not (isinstance(self.stamp_confirm, int) and self.stamp_confirm >= 1):
            raise SagtwinError(
                f"stamp_confirm: must be a whole number of values >= 1, got {self.stamp_confirm!r}"
            )
        v = self.silence_timeout_s
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise SagtwinError(f"silence_timeout_s: must be a number >= 0 (0: 6 sample periods), got {v!r}")

    @property
    def secure(self) -> bool:
        return self.security_policy != "None"


@dataclass
class ClientStats:
    """Counters of a :class:`DcsClient` (read them from any thread)."""

    connects: int = 0
    reconnects: int = 0
    samples: int = 0
    bad_values: int = 0
    stale_values: int = 0
    uncertain_values: int = 0
    rejected_writes: int = 0
    failed_writes: int = 0
    writes: int = 0
    throttled_writes: int = 0  #: write requests within their tag's minimum period (not sent at once)
    dropped_writes: int = 0  #: ... of which superseded by a newer value before the period ended
    deferred_writes: int = 0  #: ... of which sent at the end of the period (the newest value)
    server_restarts: int = 0  #: reconnects to a server with another start time
    last_timeline_reset: str = ""
    last_error: str = ""
    last_rejection: str = ""


@dataclass(frozen=True)
class WriteResult:
    """Outcome of :meth:`DcsClient.write`: ``accepted`` False -> ``reason``; else ``future``
    resolves to the server's status name (``"Good"`` when written)."""

    accepted: bool
    reason: str = ""
    future: concurrent.futures.Future | None = None
    throttled: bool = False  #: within the tag's minimum period: sent at its end unless superseded


class _Handler:
    def __init__(self, client: DcsClient) -> None:
        self._c = client

    def datachange_notification(self, node: Any, val: Any, data: Any) -> None:
        self._c._ingest_datavalue(node.nodeid, data.monitored_item.Value)

    def status_change_notification(self, status: Any) -> None:
        self._c._status_change(status)


class DcsClient:
    """The bridge client. ``on_sample(sample)`` runs on the client's asyncio thread.

    ``log(level, message)`` receives every log line (levels ``"info"``, ``"warning"``,
    ``"error"``); the default goes to the ``sagtwin.dcs_bridge`` Python logger.
    """

    def __init__(
        self,
        config: ClientConfig,
        tag_map: DcsTagMap,
        on_sample: Callable[[Sample], None],
        *,
        log: Callable[[str, str], None] | None = None,
    ) -> None:
        config.validate()
        self.config = config
        self.tag_map = tag_map
        self.on_sample = on_sample
        self._log_fn = log
        self.stats = ClientStats()
        self.state = "stopped"  #: stopped | connecting | connected | backoff | refused
        self.warnings: list[str] = []
        self.assembler = SampleAssembler(
            tag_map,
            config.max_age_s,
            config.assembly_timeout_s,
            on_reset=self._timeline_reset,
            jump_periods=config.stamp_jump_periods,
            confirm=config.stamp_confirm,
            on_stamp=lambda text: self._log("warning", f"source time: {text}"),
        )
        self.events: list[str] = []  #: timeline resets and server restarts, oldest first (last 100)
        self.last_value_mono: float | None = None  #: monotonic time of the last value change received
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._stop_evt: asyncio.Event | None = None
        self._lost: asyncio.Event | None = None
        self._ua: Any = None  # asyncua Client while connected
        self._nodeids: dict[str, Any] = {}  # tag name -> resolved ua.NodeId
        self._tag_by_nodeid: dict[Any, Tag] = {}
        self._last_write: dict[str, float] = {}
        self._pending: dict[str, float] = {}  # tag -> newest throttled value (message units)
        self._lock = threading.Lock()
        self._ever_connected = False
        self._session = False
        self._connected_mono = 0.0
        self._pinned: bytes | None = None  # the first connection's server certificate (no pin set)
        self._server_start: Any = None  # ServerStatus.StartTime of the last session

    # ---------------------------------------------------------------- logging
    def _log(self, level: str, msg: str) -> None:
        if self._log_fn is not None:
            self._log_fn(level, msg)
        else:
            getattr(_log, level if level != "warn" else "warning")(msg)

    # ---------------------------------------------------------------- silence
    @property
    def silence_limit_s(self) -> float:
        """Wall seconds without a value change after which a connected client is silent:
        ``silence_timeout_s``, or 6 sample periods of the tag map when that is 0."""
        return self.config.silence_timeout_s or 6.0 * self.tag_map.sample_period_s

    def silent_for(self) -> float | None:
        """Wall seconds since the last value change (or since the connection, if none came since),
        while connected; None when not connected."""
        if self.state != "connected":
            return None
        last = max(self.last_value_mono or -math.inf, self._connected_mono)
        return max(0.0, time.monotonic() - last)

    # ---------------------------------------------------------------- thread API
    def start(self) -> None:
        """Start the client thread (connects in the background).

        asyncua's client dumps every request at DEBUG level, the ActivateSession user token
        included (in clear when the server asks for no token encryption): that logger is held at
        INFO or above (its socket protocol at ERROR) so that no log configuration can put the
        password in a log."""
        for name in ("asyncua.client.ua_client", "asyncua.client.ua_client.UASocketProtocol"):
            lg = logging.getLogger(name)
            if lg.level < logging.INFO:
                lg.setLevel(logging.INFO)
        # its per-request ServiceFault warnings repeat what this client reports itself (once, with
        # the reason and what to do)
        sock = logging.getLogger("asyncua.client.ua_client.UASocketProtocol")
        if sock.level < logging.ERROR:
            sock.setLevel(logging.ERROR)
        if self._thread is not None:
            return
        started = threading.Event()

        def run() -> None:
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            self._loop = loop
            self._stop_evt = asyncio.Event()
            started.set()
            try:
                loop.run_until_complete(self._run())
            finally:
                try:
                    pending = [t for t in asyncio.all_tasks(loop) if not t.done()]  # deferred writes
                    for t in pending:
                        t.cancel()
                    if pending:
                        loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
                    loop.run_until_complete(loop.shutdown_asyncgens())
                finally:
                    loop.close()

        self._thread = threading.Thread(target=run, name="dcs-bridge-asyncua", daemon=True)
        self._thread.start()
        started.wait(5.0)

    def stop(self, timeout: float = 10.0) -> None:
        """Disconnect and stop the thread."""
        if self._thread is None:
            return
        if self._loop is not None and self._stop_evt is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop_evt.set)
            except RuntimeError:
                pass
        self._thread.join(timeout)
        self._thread = None
        self.state = "stopped"

    # ---------------------------------------------------------------- connection loop
    async def _run(self) -> None:
        assert self._stop_evt is not None
        attempt = 0
        while not self._stop_evt.is_set():
            self.state = "connecting"
            connected_at = None
            try:
                await self._connect()
                connected_at = time.monotonic()
                attempt = 0
                await self._serve()
            except asyncio.CancelledError:
                raise
            except ConnectionRefused as exc:
                self.state = "refused"
                self.stats.last_error = str(exc)
                self._log("error", f"connection to {self.config.endpoint} refused: {exc}")
            except Exception as exc:  # noqa: BLE001 - every transport/protocol error means: reconnect
                self.stats.last_error = _describe(exc)
                self.state = "backoff"
                level = "warning" if self._ever_connected or attempt == 0 else "info"
                self._log(level, f"DCS connection {self.config.endpoint}: {_describe(exc)}")
            finally:
                await self._teardown()
            if self._stop_evt.is_set():
                break
            if connected_at is not None and time.monotonic() - connected_at > 10 * self.config.backoff_max_s:
                attempt = 0
            delay = min(self.config.backoff_max_s, self.config.backoff_initial_s * 2.0**attempt)
            attempt += 1
            if self.state != "refused":
                self.state = "backoff"
            try:
                await asyncio.wait_for(self._stop_evt.wait(), timeout=delay)
            except TimeoutError:
                pass
        self.state = "stopped"

    def _client_cert(self) -> tuple[str, str]:
        cfg = self.config
        if cfg.certificate:
            return cfg.certificate, cfg.private_key
        d = cfg.pki_dir or os.path.join(os.path.expanduser("~"), ".sagtwin", "pki")
        pair = ensure_client_certificate(d)
        return str(pair.cert), str(pair.key)

    async def _connect(self) -> None:
        from asyncua import Client, ua
        from asyncua.crypto import security_policies

        cfg = self.config
        client = Client(cfg.endpoint, timeout=cfg.timeout_s, watchdog_intervall=cfg.watchdog_s)
        client.name = client.description = "sagtwin DCS bridge"
        client.application_uri = CLIENT_URI
        self._ua = client
        endpoints = await asyncio.wait_for(client.connect_and_get_server_endpoints(), 2 * cfg.timeout_s)

        def find(policy_uri: str, mode: Any) -> Any:
            for ep in endpoints:
                if ep.SecurityPolicyUri == policy_uri and ep.SecurityMode == mode:
                    return ep
            return None

        offered = ", ".join(
            sorted({f"{ep.SecurityPolicyUri.rsplit('#', 1)[-1]}/{ep.SecurityMode.name}" for ep in endpoints})
        )
        use_secure = cfg.secure
        ep = None
        cert_path = ""
        if use_secure:
            policy = security_policies.SecurityPolicyBasic256Sha256
            mode = getattr(ua.MessageSecurityMode, cfg.security_mode)
            ep = find(policy.URI, mode)
            if ep is None:
                if not cfg.allow_insecure:
                    raise ConnectionRefused(
                        f"the server offers no {cfg.security_policy}/{cfg.security_mode} endpoint (offers: "
                        f"{offered or 'none'}); refusing an insecure connection "
                        "(set allow_insecure: true to accept one)"
                    )
                use_secure = False
                self._warn_once(
                    f"server offers no secure endpoint ({offered}); connected INSECURE (allow_insecure)"
                )
        if not use_secure:
            if find(security_policies.SecurityPolicyNone.URI, ua.MessageSecurityMode.None_) is None:
                raise ConnectionRefused(f"the server offers no unsecured endpoint (offers: {offered})")
        else:
            cert, key = self._client_cert()
            cert_path = cert
            server_der = strip_chain(ep.ServerCertificate or b"")
            # the pin is checked on every (re)connect: a server with another certificate on the same
            # address is refused, whether the pin is configured or learnt on the first connection
            if cfg.server_certificate:
                pinned = load_certificate_der(cfg.server_certificate)  # re-read: a renewed pin applies
                what = f"the pinned server_certificate {cfg.server_certificate}"
            else:
                if self._pinned is None:
                    self._pinned = server_der
                    self._warn_once(
                        "no server_certificate pinned: trusting the certificate the server advertises on the "
                        f"first connection ({describe_certificate(server_der)}) and only it from now on"
                    )
                pinned = self._pinned
                what = (
                    "the certificate of the first connection (trust on first use; set server_certificate "
                    "or restart the bridge to accept another)"
                )
            if pinned != server_der:
                raise ConnectionRefused(
                    f"the server certificate {describe_certificate(server_der)} is not {what}: refusing a "
                    "server that may not be the DCS"
                )
            client.application_uri = _cert_uri(cert) or CLIENT_URI
            await client.set_security(policy, cert, key, server_certificate=server_der, mode=mode)
        client.set_user(cfg.username)
        client.set_password(cfg.password)
        try:
            await asyncio.wait_for(client.connect(), 3 * cfg.timeout_s)
        except ua.UaStatusCodeError as exc:
            name = type(exc).__name__
            if name in ("BadUserAccessDenied", "BadIdentityTokenInvalid", "BadIdentityTokenRejected"):
                raise ConnectionRefused(
                    f"the server refused the login of user {cfg.username!r} ({name}): "
                    "check username and password (a server may also lock a client out after failed logins)"
                ) from None
            if name == "BadCertificateUntrusted":
                mine = cert_path or "(the bridge's client certificate)"
                raise ConnectionRefused(
                    f"the server does not trust this client's certificate {mine} ({name}): add it to the "
                    f"server's trust list (sagtwin dcs-sim: --trust {mine}, or copy it into the simulator's "
                    "STATE_DIR/pki/trusted/); retrying"
                ) from None
            if name.startswith("BadCertificate") or name in (
                "BadSecurityChecksFailed",
                "BadSecurityPolicyRejected",
                "BadSecurityModeRejected",
            ):
                raise ConnectionRefused(
                    f"the server rejected the secure channel ({name}): check certificates"
                ) from None
            raise
        self._session = True
        await self._check_server_start(client)
        await self._resolve_nodes(client)
        # "connected" only once the tags are resolved: a write accepted before would find no node
        self._connected_mono = time.monotonic()
        self.state = "connected"
        self.stats.connects += 1
        if self._ever_connected:
            self.stats.reconnects += 1
        self._ever_connected = True
        self._log("info", f"connected to {cfg.endpoint} ({'secure' if use_secure else 'INSECURE'})")

    async def _check_server_start(self, client: Any) -> None:
        """A server with another ``ServerStatus.StartTime`` than the last session's restarted: its
        source timestamps may start a new timeline (a simulator, a DCS clock), so start afresh."""
        from asyncua import ua

        try:
            start = await client.get_node(ua.NodeId(ua.ObjectIds.Server_ServerStatus_StartTime)).read_value()
        except Exception:  # noqa: BLE001 - a server without it: the step-back rule still applies
            start = None
        if start is None:
            return
        previous, self._server_start = self._server_start, start
        if previous is not None and start != previous:
            self.stats.server_restarts += 1
            self.assembler.reset(
                f"the DCS server restarted (start time {_iso(previous.timestamp())} -> "
                f"{_iso(start.timestamp())}): samples resume on its timeline"
            )

    def _timeline_reset(self, reason: str) -> None:
        self.stats.last_timeline_reset = reason
        self.events.append(reason)
        del self.events[:-100]
        self._log("warning", f"timeline reset: {reason}")

    def _warn_once(self, msg: str) -> None:
        if msg not in self.warnings:
            self.warnings.append(msg)
            self._log("warning", msg)

    async def _resolve_nodes(self, client: Any) -> None:
        from asyncua import ua

        nodeids: dict[str, Any] = {}
        for t in self.tag_map.tags.values():
            nid = ua.NodeId.from_string(t.node_id)
            uri = getattr(nid, "NamespaceUri", None)
            if uri:
                idx = await client.get_namespace_index(uri)
                nid = ua.NodeId(nid.Identifier, idx, nid.NodeIdType)
            nodeids[t.name] = nid
        self._nodeids = nodeids
        self._tag_by_nodeid = {nodeids[t.name]: t for t in self.tag_map.reads}

    async def _serve(self) -> None:
        from asyncua import ua

        client = self._ua
        assert client is not None and self._stop_evt is not None
        self._lost = asyncio.Event()

        async def lost(_exc: Exception) -> None:
            if self._lost is not None:
                self._lost.set()

        client.connection_lost_callback = lost
        by_period: dict[float, list[Tag]] = {}
        for t in self.tag_map.reads:
            if t.mode == "subscription":
                by_period.setdefault(t.period_s, []).append(t)
        polled = [t for t in self.tag_map.reads if t.mode == "poll"]
        if polled:  # seed the polled tags before the first subscribed values arrive
            dvs = await client.read_attributes([client.get_node(self._nodeids[t.name]) for t in polled])
            for t, dv in zip(polled, dvs):
                self._ingest(t, dv)
        handler = _Handler(self)
        flt = ua.DataChangeFilter(Trigger=ua.DataChangeTrigger.StatusValueTimestamp)
        for period, tags in by_period.items():
            sub = await client.create_subscription(period * 1000.0, handler)
            reqs = [
                sub._make_monitored_item_request(
                    client.get_node(self._nodeids[t.name]),
                    ua.AttributeIds.Value,
                    flt,
                    100,
                    ua.MonitoringMode.Reporting,
                    0.0,
                )
                for t in tags
            ]
            results = await sub.create_monitored_items(reqs)
            for t, r in zip(tags, results):
                if isinstance(r, ua.StatusCode):
                    self.assembler.excluded.add(t.name)
                    self._log("error", f"tag {t.name} ({t.node_id}): cannot subscribe: {r.name}")
                else:
                    self.assembler.excluded.discard(t.name)
        polls: dict[float, list[Tag]] = {}
        for t in self.tag_map.reads:
            if t.mode == "poll":
                polls.setdefault(t.period_s, []).append(t)
        tasks = [asyncio.create_task(self._poll_loop(client, p, tags)) for p, tags in polls.items()]
        try:
            while not self._stop_evt.is_set() and not self._lost.is_set():
                for task in tasks:
                    if task.done():
                        task.result()  # re-raise a poll failure: reconnect
                await client.check_connection()
                for s in self.assembler.flush_due():
                    self._deliver(s)
                try:
                    await asyncio.wait_for(self._stop_evt.wait(), timeout=0.1)
                except TimeoutError:
                    pass
            if self._lost.is_set() and not self._stop_evt.is_set():
                raise ConnectionError("connection to the server lost")
        finally:
            for task in tasks:
                task.cancel()
            for s in self.assembler.flush():
                self._deliver(s)

    async def _poll_loop(self, client: Any, period: float, tags: list[Tag]) -> None:
        from asyncua import ua

        nodes = [client.get_node(self._nodeids[t.name]) for t in tags]
        while True:
            t0 = time.monotonic()
            dvs = await client.read_attributes(nodes, ua.AttributeIds.Value)
            for t, dv in zip(tags, dvs):
                self._ingest(t, dv)
            for s in self.assembler.check():
                self._deliver(s)
            await asyncio.sleep(max(0.0, period - (time.monotonic() - t0)))

    async def _teardown(self) -> None:
        client, self._ua = self._ua, None
        if client is None:
            return
        client.connection_lost_callback = None
        session, self._session = self._session, False
        try:
            if session and self._lost is not None and not self._lost.is_set():
                await asyncio.wait_for(client.disconnect(), 2.0)
            elif session:
                await asyncio.wait_for(client.close_session(), 0.5)  # stops asyncua's watchdog tasks
        except (TimeoutError, asyncio.CancelledError, Exception):  # noqa: BLE001 - dropping it anyway
            pass
        try:
            client.disconnect_socket()
        except Exception:  # noqa: BLE001
            pass
        if self.state == "connected":
            self.state = "backoff"

    # ---------------------------------------------------------------- reading
    def _status_change(self, status: Any) -> None:
        self._log("warning", f"subscription status change: {status}")
        if self._lost is not None:
            self._lost.set()

    def _ingest_datavalue(self, nodeid: Any, dv: Any) -> None:
        tag = self._tag_by_nodeid.get(nodeid)
        if tag is None:
            return
        self._ingest(tag, dv)

    def _ingest(self, tag: Tag, dv: Any) -> None:
        if dv.StatusCode is not None and dv.StatusCode.value == _BAD_WAITING_FOR_INITIAL_DATA:
            return  # the server has no value yet: no measurement, no sample
        q = status_quality(dv.StatusCode)
        raw = dv.Value.Value if dv.Value is not None else None
        value = _raw_float(raw)
        if isinstance(raw, bool) and tag.field not in BOOL_FIELDS:
            value = math.nan  # a Boolean for a measurement: the tag's type is wrong, no value
        if q != QUALITY_BAD and not math.isfinite(value):
            q = QUALITY_BAD  # a null, non-numeric or array value with a good status
        if q != QUALITY_BAD:
            value = (1.0 if value != 0 else 0.0) if tag.field in BOOL_FIELDS else tag.to_field(value)
            if not math.isfinite(value):
                q = QUALITY_BAD  # finite in DCS units, beyond float range once scaled (1e308 MW)
        if q == QUALITY_BAD:
            value = math.nan
        # the source timestamp, else the server's, else now (OPC UA's DateTime 0 is "no timestamp")
        stamps = (t.timestamp() for t in (dv.SourceTimestamp, dv.ServerTimestamp) if t and t.year > 1601)
        source_ts = next(stamps, time.time())
        prev = self.assembler.latest.get(tag.name)
        if prev is None or source_ts != prev.source_ts:
            self.last_value_mono = time.monotonic()
        for s in self.assembler.add(tag.name, value, q, source_ts):
            self._deliver(s)

    def _deliver(self, s: Sample) -> None:
        st = self.stats
        st.samples += 1
        for fq in s.field_quality.values():
            if fq == QUALITY_BAD:
                st.bad_values += 1
            elif fq == QUALITY_STALE:
                st.stale_values += 1
            elif fq == QUALITY_UNCERTAIN:
                st.uncertain_values += 1
        try:
            self.on_sample(s)
        except Exception as exc:  # noqa: BLE001 - a consumer bug must not kill the connection
            self._log("error", f"sample callback failed: {exc!r}")

    # ---------------------------------------------------------------- writing
    def write(self, tag_or_field: str, value: float) -> WriteResult:
        """Write ``value`` (message units) to a whitelisted write tag, given by tag name or field.

        Rejections (not a write tag, out of bounds, not finite, not connected) are logged with the
        reason and nothing is sent. Thread-safe; returns at once.
        """
        tag = self.tag_map.tags.get(tag_or_field) or self.tag_map.write_tag_for_field(tag_or_field)
        if tag is None or tag.direction != "write":
            what = (
                f"tag {tag_or_field!r} is not a whitelisted write tag"
                if tag is None
                else tag.check_bounds(value)
            )
            return self._reject(str(what))
        try:
            v = float(value)
        except (TypeError, ValueError):
            return self._reject(f"value {value!r} for tag {tag.name!r} is not a number")
        reason = tag.check_bounds(v)
        if reason is not None:
            return self._reject(reason)
        loop = self._loop
        if loop is None or self._ua is None or self.state != "connected":
            return self._reject(f"not connected to the DCS: write of {tag.name!r} dropped")
        now = time.monotonic()
        with self._lock:
            last = self._last_write.get(tag.name)
            throttled = tag.period_s > 0 and last is not None and now - last < tag.period_s
            if throttled:
                assert last is not None
                self.stats.throttled_writes += 1
                schedule = tag.name not in self._pending
                if not schedule:
                    self.stats.dropped_writes += 1  # the value waiting for the period's end is superseded
                self._pending[tag.name] = v
                due = last + tag.period_s
            else:
                self._last_write[tag.name] = now
                if self._pending.pop(tag.name, None) is not None:
                    self.stats.dropped_writes += 1
        if not throttled:
            fut = asyncio.run_coroutine_threadsafe(self._write(tag, tag.to_raw(v)), loop)
            return WriteResult(True, "", fut)
        if schedule:
            asyncio.run_coroutine_threadsafe(self._write_when_due(tag, due), loop)
        return WriteResult(
            False,
            f"tag {tag.name!r} was written less than {tag.period_s:g} s ago: its newest value is written "
            "when the period ends",
            throttled=True,
        )

    async def _write_when_due(self, tag: Tag, due_mono: float) -> None:
        """Write the newest throttled value of ``tag`` at the end of its minimum period."""
        await asyncio.sleep(max(0.0, due_mono - time.monotonic()))
        with self._lock:
            v = self._pending.pop(tag.name, None)
            if v is None:
                return
            self._last_write[tag.name] = time.monotonic()
        if self._ua is None or self.state != "connected":
            self._reject(f"not connected to the DCS: deferred write of {tag.name!r} dropped")
            return
        self.stats.deferred_writes += 1
        await self._write(tag, tag.to_raw(v))

    def _reject(self, reason: str) -> WriteResult:
        self.stats.rejected_writes += 1
        self.stats.last_rejection = reason
        self._log("warning", f"write rejected: {reason}")
        return WriteResult(False, reason)

    async def _write(self, tag: Tag, raw: float) -> str:
        from asyncua import ua

        client = self._ua
        if client is None:
            self.stats.failed_writes += 1
            return "BadNotConnected"
        dv = ua.DataValue(ua.Variant(float(raw), ua.VariantType.Double))
        try:
            res = await client.uaclient.write_attributes(
                [self._nodeids[tag.name]], [dv], ua.AttributeIds.Value
            )
            status = res[0]
            name = status.name
            ok = status.is_good()
        except ua.UaStatusCodeError as exc:
            name, ok = type(exc).__name__, False
        except Exception as exc:  # noqa: BLE001 - connection trouble: reported, not raised
            name, ok = _describe(exc), False
        if ok:
            self.stats.writes += 1
        else:
            self.stats.failed_writes += 1
            self._log("warning", f"write of {tag.name!r} failed on the server: {name}")
        return name


def _describe(exc: BaseException) -> str:
    text = str(exc).strip()
    name = type(exc).__name__
    if isinstance(exc, (asyncio.TimeoutError, TimeoutError)):
        return "timed out"
    if isinstance(exc, ConnectionRefusedError) or "Connect call failed" in text:
        return "server not reachable (connection refused)"
    return f"{name}: {text}" if text and text != name else name


def _cert_uri(path: str) -> str | None:
    from cryptography import x509

    data = Path(path).read_bytes()
    try:
        cert = (
            x509.load_pem_x509_certificate(data)
            if data.lstrip().startswith(b"-----BEGIN")
            else x509.load_der_x509_certificate(data)
        )
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        uris = san.get_values_for_type(x509.UniformResourceIdentifier)
    except Exception:  # noqa: BLE001 - the certificate is checked again by asyncua
        return None
    return uris[0] if uris else None
