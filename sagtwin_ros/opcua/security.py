"""The OPC UA server's security gate (ROS-free): secure channels only, a client trust list and
throttled, locked-out password guessing. :mod:`sagtwin_ros.opcua.server` (``sagtwin dcs-sim``)
uses it; the design is the one to ask of a real DCS's OPC UA server.

asyncua advertises the endpoints it is told to, but its server still accepts a session on a
SecurityPolicy None channel (every connection starts with the None policy, so a client that opens
its channel with None gets it) and takes a plain-text password there. :class:`GuardedServer`
replaces asyncua's per-connection message processor with one that

- lets a channel that is not Basic256Sha256 / SignAndEncrypt, or whose client certificate is not in
  the trust list, do only discovery (GetEndpoints, FindServers: what a client needs to learn the
  server certificate) and refuses everything else, from CreateSession on, with a ServiceFault
  (``BadSecurityPolicyRejected``, ``BadSecurityModeRejected``, ``BadCertificateUntrusted``, ...)
  and closes the connection, whatever endpoints the server advertises;
- refuses a secure channel it cannot open (for example Sign-only when only SignAndEncrypt is
  configured) with an OPC UA Error message instead of asyncua's logged traceback;
- requires the CreateSession client certificate to be the channel's;
- delays every failed login of a client (peer host + user name) by ``delay_s * 2**(k-1)``
  (capped at :data:`MAX_LOGIN_DELAY_S`) and locks that client out for ``lockout_s`` after
  ``max_failures`` failures in a row: during the lockout even the right password is refused.

:class:`TrustList` is a directory of trusted client certificates (DER or PEM, matched by
SHA-256 thumbprint, re-read at every channel, so a certificate copied in is trusted from the
client's next attempt on); a refused certificate is saved to a ``rejected/`` directory beside it,
from where an administrator can move it (or ``sagtwin dcs-sim --trust FILE``).

No log line, diagnostic or exception text of this module holds a password.
"""

from __future__ import annotations

import asyncio
import contextvars
import hashlib
import logging
import math
import os
import re
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sagtwin_ros.errors import SagtwinError
from sagtwin_ros.files import write_bytes_atomic

_log = logging.getLogger("sagtwin.dcs_sim")
MAX_LOGIN_DELAY_S = 3.0  #: cap of the delay of one failed login (below common client request timeouts)
_CERT_SUFFIXES = (".der", ".pem", ".crt", ".cer")


# ---------------------------------------------------------------------------------- certificates
def strip_chain(der: bytes) -> bytes:
    """The first certificate of a DER certificate chain (OPC UA may send a chain)."""
    if len(der) < 4:
        return der
    n = int.from_bytes(der[2:4], "big") + 4
    return der[:n]


def thumbprint(der: bytes) -> str:
    """SHA-256 thumbprint of a DER certificate, hex."""
    return hashlib.sha256(strip_chain(der)).hexdigest()


def load_certificate_der(path: str | os.PathLike[str]) -> bytes:
    """A certificate file (DER or PEM) as DER bytes; :class:`SagtwinError` if it is none."""
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SagtwinError(f"{p}: cannot read the certificate: {exc.strerror}") from None
    try:
        if data.lstrip().startswith(b"-----BEGIN"):
            return x509.load_pem_x509_certificate(data).public_bytes(Encoding.DER)
        return x509.load_der_x509_certificate(strip_chain(data)).public_bytes(Encoding.DER)
    except ValueError:
        raise SagtwinError(f"{p}: not an X.509 certificate (DER or PEM)") from None


def describe_certificate(der: bytes) -> str:
    """``CN=..., urn:... (SHA-256 ab12cd34...)`` for log lines."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    tp = thumbprint(der)[:16]
    try:
        cert = x509.load_der_x509_certificate(strip_chain(der))
    except ValueError:
        return f"an unreadable certificate (SHA-256 {tp}...)"
    cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    name = f"CN={cn[0].value}" if cn else cert.subject.rfc4514_string()
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        uris = san.get_values_for_type(x509.UniformResourceIdentifier)
    except x509.ExtensionNotFound:
        uris = []
    return f"{name}{', ' + uris[0] if uris else ''} (SHA-256 {tp}...)"


class TrustList:
    """Trusted client certificates: the files of ``directory`` (``*.der``, ``*.pem``, ``*.crt``,
    ``*.cer``), matched by SHA-256 thumbprint; refused ones are saved to ``rejected_dir``."""

    def __init__(self, directory: str | os.PathLike[str], rejected_dir: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)
        self.rejected_dir = Path(rejected_dir)
        for d in (self.directory, self.rejected_dir):
            try:
                d.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise SagtwinError(f"cannot create the certificate directory {d}: {exc.strerror}") from None

    def thumbprints(self) -> set[str]:
        """Thumbprints of the trusted certificates (re-read from the directory at every call;
        unreadable files are skipped with a warning)."""
        out: set[str] = set()
        for p in sorted(self.directory.iterdir()):
            if p.suffix.lower() not in _CERT_SUFFIXES or not p.is_file():
                continue
            try:
                out.add(thumbprint(load_certificate_der(p)))
            except SagtwinError as exc:
                _log.warning("dcs-sim: trust list: %s (skipped)", exc)
        return out

    def is_trusted(self, der: bytes) -> bool:
        return thumbprint(der) in self.thumbprints()

    def add(self, path: str | os.PathLike[str]) -> Path:
        """Trust the certificate file ``path``: write it (DER) into the trust list; returns the file."""
        der = load_certificate_der(path)
        dest = self.directory / f"{_safe_stem(Path(path).stem)}_{thumbprint(der)[:12]}.der"
        if thumbprint(der) not in self.thumbprints():
            write_bytes_atomic(dest, der)
        return dest

    def reject(self, der: bytes) -> Path:
        """Save a refused certificate to ``rejected_dir`` (so that an administrator can trust it)."""
        dest = self.rejected_dir / f"{thumbprint(der)[:16]}.der"
        if not dest.exists():
            try:
                write_bytes_atomic(dest, strip_chain(der))
            except OSError as exc:
                _log.warning("dcs-sim: cannot save the refused certificate to %s: %s", dest, exc.strerror)
        return dest


def _safe_stem(stem: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", stem)[:40] or "client"


# ---------------------------------------------------------------------------------- logins
@dataclass
class _Record:
    failures: int = 0
    last_failure: float = 0.0
    locked_until: float = 0.0
    refused_while_locked: int = 0


class LoginThrottle:
    """Failed logins per client key (peer host, user name): a growing delay, then a lockout.

    Args:
        max_failures: failures in a row that lock the key out (>= 1).
        lockout_s: how long a locked key is refused, s (> 0).
        delay_s: delay of the first failed login, s (>= 0); it doubles with every further failure
            of the key, up to :data:`MAX_LOGIN_DELAY_S`.
        clock: monotonic time source, s.
    """

    def __init__(
        self,
        max_failures: int = 5,
        lockout_s: float = 300.0,
        delay_s: float = 0.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if isinstance(max_failures, bool) or not isinstance(max_failures, int) or max_failures < 1:
            raise SagtwinError(f"dcs-sim: --login-failures must be an integer >= 1, got {max_failures!r}")
        if not (isinstance(lockout_s, (int, float)) and math.isfinite(lockout_s) and lockout_s > 0):
            raise SagtwinError(f"dcs-sim: --lockout must be a number of seconds > 0, got {lockout_s!r}")
        if not (isinstance(delay_s, (int, float)) and math.isfinite(delay_s) and delay_s >= 0):
            raise SagtwinError(f"dcs-sim: --login-delay must be a number of seconds >= 0, got {delay_s!r}")
        self.max_failures = int(max_failures)
        self.lockout_s = float(lockout_s)
        self.delay_s = float(delay_s)
        self._clock = clock
        self._records: dict[tuple[str, str], _Record] = {}

    def _prune(self, now: float) -> None:
        if len(self._records) < 1024:
            return
        horizon = max(self.lockout_s, 60.0)
        old = [
            k for k, r in self._records.items() if now - r.last_failure > horizon and now >= r.locked_until
        ]
        for k in old:
            del self._records[k]

    def locked_for(self, key: tuple[str, str]) -> float:
        """Seconds the key stays locked out (0 when it may try)."""
        r = self._records.get(key)
        if r is None:
            return 0.0
        now = self._clock()
        if r.locked_until and now >= r.locked_until:
            del self._records[key]  # the lockout is over: a fresh start
            return 0.0
        return max(0.0, r.locked_until - now)

    def failure(self, key: tuple[str, str]) -> tuple[float, bool, int]:
        """Record a failed login: (delay before answering, s; locked out now; failures in a row)."""
        now = self._clock()
        self._prune(now)
        r = self._records.setdefault(key, _Record())
        r.failures += 1
        r.last_failure = now
        locked = r.failures >= self.max_failures
        if locked:
            r.locked_until = now + self.lockout_s
        return self.delay_for(r.failures), locked, r.failures

    def refused_while_locked(self, key: tuple[str, str]) -> int:
        """Count a login refused during the lockout; returns the count of the current lockout."""
        r = self._records.setdefault(key, _Record())
        r.refused_while_locked += 1
        return r.refused_while_locked

    def delay_for(self, failures: int) -> float:
        """Delay of the ``failures``-th failed login in a row, s."""
        if failures < 1 or self.delay_s == 0:
            return 0.0
        return min(MAX_LOGIN_DELAY_S, self.delay_s * 2.0 ** (failures - 1))

    def success(self, key: tuple[str, str]) -> None:
        self._records.pop(key, None)


def _printable(text: Any, limit: int = 64) -> str:
    """A user name as a log-safe repr (control characters escaped, truncated)."""
    s = str(text)
    return repr(s if len(s) <= limit else s[:limit] + "...")


# ---------------------------------------------------------------------------------- the gate
@dataclass(frozen=True)
class GatePolicy:
    """What :class:`GuardedServer` lets through.

    ``enforce=False`` (the simulator's ``insecure`` test mode only) switches the gate off.
    """

    trust: TrustList | None
    throttle: LoginThrottle
    enforce: bool = True


_PROCESSOR: contextvars.ContextVar[Any] = contextvars.ContextVar("sagtwin_opcua_processor", default=None)
_REPEAT_S = 60.0  # the same refusal (peer, reason) is logged at most once per this period, s
_last_logged: dict[tuple[str, ...], float] = {}


def _first_in_a_while(*key: str) -> bool:
    """True when this refusal was not logged in the last :data:`_REPEAT_S` (a retrying client
    must not flood the log); the refusal itself happens every time."""
    now = time.monotonic()
    if now - _last_logged.get(key, -math.inf) < _REPEAT_S:
        return False
    if len(_last_logged) > 4096:
        _last_logged.clear()
    _last_logged[key] = now
    return True


class PasswordUserManager:
    """One user name and password; anonymous and every other user are refused. Failed logins are
    throttled and locked out per (peer host, user name) with the server's :class:`LoginThrottle`."""

    def __init__(self, username: str, password: str, throttle: LoginThrottle) -> None:
        self._username = username
        self._password = password
        self.throttle = throttle
        self.refused = 0  #: logins refused (wrong credentials or locked out)

    def __repr__(self) -> str:
        return f"PasswordUserManager(user={self._username!r})"

    def get_user(
        self, iserver: Any, username: str | None = None, password: str | None = None, certificate: Any = None
    ) -> Any:
        import secrets

        from asyncua.crypto.permission_rules import User, UserRole

        proc = _PROCESSOR.get()
        peer = proc.peer_host if proc is not None else "?"
        if username is None or password is None:
            _log.warning("dcs-sim: refused an anonymous or certificate login from %s", peer)
            self.refused += 1
            return None
        key = (peer, str(username))
        who = f"user {_printable(username)} from {peer}"
        left = self.throttle.locked_for(key)
        if left > 0:
            self.refused += 1
            n = self.throttle.refused_while_locked(key)
            if proc is not None:  # as slow as the last failure before the lockout
                proc.login_delay = self.throttle.delay_for(self.throttle.max_failures)
            if n == 1 or n % 10 == 0:
                _log.warning(
                    "dcs-sim: refused the login of %s: locked out for another %.0f s (%d attempt(s) "
                    "during the lockout)",
                    who,
                    left,
                    n,
                )
            return None
        ok_user = secrets.compare_digest(str(username).encode(), self._username.encode())
        ok_pw = secrets.compare_digest(str(password).encode(), self._password.encode())
        if ok_user and ok_pw:
            self.throttle.success(key)
            return User(role=UserRole.User, name=username)
        self.refused += 1
        delay, locked, k = self.throttle.failure(key)
        if proc is not None:
            proc.login_delay = delay
        if locked:
            _log.warning(
                "dcs-sim: refused the login of %s (wrong user name or password, %d failures in a row): "
                "locked out for %.0f s",
                who,
                k,
                self.throttle.lockout_s,
            )
        else:
            _log.warning(
                "dcs-sim: refused the login of %s (wrong user name or password, failure %d of %d; answer "
                "delayed %.1f s)",
                who,
                k,
                self.throttle.max_failures,
                delay,
            )
        return None


def _guarded_processor_class() -> type:
    from asyncua import ua
    from asyncua.common.utils import ServiceError
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
    from asyncua.server.uaprocessor import UaProcessor
    from asyncua.ua.ua_binary import struct_from_binary, uatcp_to_binary

    ids = ua.ObjectIds
    discovery = {
        ua.NodeId(ids.GetEndpointsRequest_Encoding_DefaultBinary),
        ua.NodeId(ids.FindServersRequest_Encoding_DefaultBinary),
        ua.NodeId(ids.FindServersOnNetworkRequest_Encoding_DefaultBinary),
        ua.NodeId(ids.CloseSecureChannelRequest_Encoding_DefaultBinary),
    }
    create_session = ua.NodeId(ids.CreateSessionRequest_Encoding_DefaultBinary)
    activate_session = ua.NodeId(ids.ActivateSessionRequest_Encoding_DefaultBinary)
    sign_and_encrypt = ua.MessageSecurityMode.SignAndEncrypt

    class GuardedProcessor(UaProcessor):
        """asyncua's processor behind the gate of :class:`GatePolicy` (see the module doc)."""

        def __init__(self, gate: GatePolicy, *args: Any) -> None:
            super().__init__(*args)
            self.gate = gate
            peer = self.name if isinstance(self.name, tuple) else (str(self.name),)
            self.peer_host = str(peer[0])
            self.login_delay = 0.0
            self._refusal: tuple[int, str] | None = (
                ua.StatusCodes.BadSecurityPolicyRejected,
                "no secure channel",
            )
            self._channel_cert: bytes | None = None

        # -------------------------------------------------------------- secure channel
        def _judge_channel(self) -> tuple[int, str] | None:
            pol = self._connection.security_policy
            uri = str(getattr(pol, "URI", "")).rsplit("#", 1)[-1]
            mode = getattr(pol, "Mode", ua.MessageSecurityMode.None_)
            if pol.URI != SecurityPolicyBasic256Sha256.URI:
                return ua.StatusCodes.BadSecurityPolicyRejected, f"a {uri} secure channel"
            if mode != sign_and_encrypt:
                return ua.StatusCodes.BadSecurityModeRejected, f"a {uri}/{mode.name} secure channel"
            der = pol.peer_certificate
            if not der:
                return ua.StatusCodes.BadCertificateInvalid, "a secure channel without a client certificate"
            der = strip_chain(der)
            self._channel_cert = der
            from cryptography import x509

            try:
                cert = x509.load_der_x509_certificate(der)
            except ValueError:
                return ua.StatusCodes.BadCertificateInvalid, "an unreadable client certificate"
            now = datetime.now(UTC)
            if not (cert.not_valid_before_utc <= now <= cert.not_valid_after_utc):
                return ua.StatusCodes.BadCertificateTimeInvalid, (
                    f"an expired or not yet valid client certificate {describe_certificate(der)}"
                )
            trust = self.gate.trust
            if trust is not None and not trust.is_trusted(der):
                saved = trust.reject(der)
                if not _first_in_a_while("untrusted", self.peer_host, thumbprint(der)):
                    return ua.StatusCodes.BadCertificateUntrusted, "an untrusted client certificate"
                _log.warning(
                    "dcs-sim: refused the untrusted client certificate %s from %s; saved to %s: trust it "
                    "with `sagtwin dcs-sim --trust %s` (or copy it into %s)",
                    describe_certificate(der),
                    self.peer_host,
                    saved,
                    saved,
                    trust.directory,
                )
                return ua.StatusCodes.BadCertificateUntrusted, "an untrusted client certificate"
            return None

        def open_secure_channel(self, algohdr: Any, seqhdr: Any, body: Any) -> None:
            renewal = self._connection.is_open()
            super().open_secure_channel(algohdr, seqhdr, body)
            if not renewal:
                self._refusal = self._judge_channel() if self.gate.enforce else None

        async def process(self, header: Any, body: Any) -> bool:
            try:
                return await super().process(header, body)
            except Exception as exc:  # noqa: BLE001 - a channel we cannot open: refuse it cleanly
                if header.MessageType != ua.MessageType.SecureOpen:
                    raise
                if _first_in_a_while("open", self.peer_host, type(exc).__name__):
                    _log.warning(
                        "dcs-sim: refused a secure channel from %s (%s): this server opens Basic256Sha256/"
                        "SignAndEncrypt channels only",
                        self.peer_host,
                        type(exc).__name__,
                    )
                err = ua.ErrorMessage(
                    ua.StatusCode(ua.StatusCodes.BadSecurityPolicyRejected),
                    "only Basic256Sha256/SignAndEncrypt secure channels are accepted",
                )
                self._transport.write(uatcp_to_binary(ua.MessageType.Error, err))
                return False

        # -------------------------------------------------------------- services
        def _fault(self, requesthdr: Any, seqhdr: Any, code: int) -> bool:
            response = ua.ServiceFault()
            response.ResponseHeader.ServiceResult = ua.StatusCode(code)
            self.send_response(requesthdr.RequestHandle, seqhdr, response)
            return False  # the caller closes the connection

        async def _process_message(self, typeid: Any, requesthdr: Any, seqhdr: Any, body: Any) -> bool:
            if self._refusal is not None and self.gate.enforce and typeid not in discovery:
                code, what = self._refusal
                if code == ua.StatusCodes.BadCertificateUntrusted or not _first_in_a_while(
                    "channel", self.peer_host, what
                ):
                    return self._fault(requesthdr, seqhdr, code)  # logged when the channel opened
                _log.warning(
                    "dcs-sim: refused a %s request from %s on %s (%s): sessions need a trusted client "
                    "certificate on a Basic256Sha256/SignAndEncrypt channel",
                    _service_name(typeid),
                    self.peer_host,
                    what,
                    ua.StatusCode(code).name,
                )
                return self._fault(requesthdr, seqhdr, code)
            if typeid == create_session and self.gate.enforce:
                params = struct_from_binary(ua.CreateSessionParameters, body.copy())
                given = strip_chain(params.ClientCertificate or b"")
                if not given or given != self._channel_cert:
                    _log.warning(
                        "dcs-sim: refused a CreateSession from %s: its client certificate is not the secure "
                        "channel's",
                        self.peer_host,
                    )
                    return self._fault(requesthdr, seqhdr, ua.StatusCodes.BadCertificateInvalid)
            if typeid != activate_session:
                return await super()._process_message(typeid, requesthdr, seqhdr, body)
            self.login_delay = 0.0
            token = _PROCESSOR.set(self)
            try:
                return await super()._process_message(typeid, requesthdr, seqhdr, body)
            except (ServiceError, ua.UaStatusCodeError):
                if self.login_delay > 0:
                    await asyncio.sleep(self.login_delay)  # only this connection waits
                raise
            finally:
                _PROCESSOR.reset(token)

    return GuardedProcessor


def _service_name(typeid: Any) -> str:
    from asyncua import ua

    try:
        name = ua.ObjectIdNames[typeid.Identifier]
    except (KeyError, AttributeError):
        return str(typeid)
    return name.replace("Request_Encoding_DefaultBinary", "")


def guarded_server_class() -> type:
    """An asyncua ``Server`` subclass whose connections go through the gate of ``server.gate``
    (a :class:`GatePolicy`, set before :meth:`start`)."""
    from asyncua import Server
    from asyncua.server.binary_server_asyncio import BinaryServer, OPCUAProtocol
    from asyncua.server.uaprocessor import UaProcessor

    processor_cls = _guarded_processor_class()

    class GuardedProtocol(OPCUAProtocol):
        gate: GatePolicy

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            # replace the processor asyncua made (nothing has been received yet)
            assert isinstance(self.processor, UaProcessor)
            self.processor = processor_cls(self.gate, self.iserver, self.transport, self.limits)
            self.processor.set_policies(self.policies)

    class GuardedBinaryServer(BinaryServer):
        def __init__(self, gate: GatePolicy, *args: Any) -> None:
            super().__init__(*args)
            self.gate = gate

        def _make_protocol(self) -> OPCUAProtocol:
            proto = GuardedProtocol(
                iserver=self.iserver,
                policies=self._policies,
                clients=self.clients,
                closing_tasks=self.closing_tasks,
                limits=self.limits,
            )
            proto.gate = self.gate
            return proto

    class GuardedServer(Server):
        gate: GatePolicy

        async def start(self) -> None:
            # asyncua's Server.start with the guarded socket server
            from asyncua.crypto import uacrypto

            if self.iserver.certificate is not None:
                uacrypto.check_certificate(
                    self.iserver.certificate, self._application_uri, __import__("socket").gethostname()
                )
            await self._setup_server_nodes()
            # ask clients to encrypt the password with the server certificate even inside the
            # encrypted channel (asyncua asks for none there): the password is then nowhere in clear
            # outside the server process, not even in a client's debug dump of its requests
            from asyncua import ua
            from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

            for edp in self.iserver.endpoints:
                for tok in edp.UserIdentityTokens:
                    if tok.TokenType == ua.UserTokenType.UserName:
                        tok.SecurityPolicyUri = SecurityPolicyBasic256Sha256.URI
            await self.iserver.start()
            try:
                host, port = self._get_bind_socket_info()
                self.bserver = GuardedBinaryServer(self.gate, self.iserver, host, port, self.limits)
                self.bserver.set_policies(self._policies)
                await self.bserver.start()
            except Exception:
                await self.iserver.stop()
                raise

    return GuardedServer


def trust_files(trust: TrustList, files: Iterable[str | os.PathLike[str]]) -> list[Path]:
    """``--trust FILE``: add each certificate file to the trust list; returns the written files."""
    return [trust.add(f) for f in files]
