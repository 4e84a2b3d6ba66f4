"""The live view: the graph's topics served over the Foxglove WebSocket protocol (no ROS import).

A Foxglove or Lichtblick app connects to ``ws://<host>:<port>`` (default ``ws://127.0.0.1:8765``)
and sees one channel per topic, advertised with its ``ros2msg`` schema (the message definition,
dependencies included, as the bag stores it) and ``cdr`` encoding: the app decodes every message
itself, so the bytes a node published are forwarded as they are, without deserialisation.

:class:`LiveView` wraps the server of the ``foxglove-sdk`` package (its Rust core does the
WebSocket work on its own threads; :meth:`LiveView.log` only queues). The recorder node runs one
(``foxglove: true``) and forwards each message it takes, so the view shows exactly what the bag
gets, with the same log time (the middleware's reception time, ns since the epoch). The server
binds to ``127.0.0.1`` unless told otherwise: on a plant network, serving beyond the host is the
user's decision (``foxglove_host``), never a default.
"""

from __future__ import annotations

from typing import Any

from sagtwin_ros.errors import SagtwinError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765  #: the port Foxglove's apps try first
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
#: Messages queued per client before the server drops the oldest for it (a slow viewer never slows
#: the recorder); ~10 MB at the graph's largest messages (a forecast, ~1 kB).
BACKLOG_MESSAGES = 10_000


class LiveView:
    """A Foxglove WebSocket server with one channel per advertised topic.

    ``port`` 0 takes a free port (see :attr:`port`). A port already in use raises
    :class:`~sagtwin_ros.errors.SagtwinError` naming the setting to change.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, name: str = "sagtwin") -> None:
        import foxglove

        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise SagtwinError(f"live view: foxglove_port must be an integer 0..65535, got {port!r}")
        self._fg = foxglove
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=port, context=self._ctx, message_backlog_size=BACKLOG_MESSAGES
            )
        except Exception as exc:  # the SDK raises its own error types (e.g. the port is taken)
            raise SagtwinError(
                f"live view: cannot serve on {host}:{port}: {exc} (set foxglove_port to a free port)"
            ) from None
        self.host = host
        self._channels: dict[str, Any] = {}
        self.forwarded = 0  #: messages handed to the server
        self.errors = 0  #: messages the server refused (counted, never raised)

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return int(self._server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def topics(self) -> list[str]:
        return sorted(self._channels)

    def advertise(self, topic: str, type_name: str, definition: str) -> None:
        """Offer ``topic`` (ROS type ``pkg/msg/Type``, its full ``ros2msg`` definition) to clients."""
        if topic in self._channels:
            return
        schema = self._fg.Schema(name=type_name, encoding=SCHEMA_ENCODING, data=definition.encode())
        self._channels[topic] = self._fg.Channel(
            topic, schema=schema, message_encoding=MESSAGE_ENCODING, context=self._ctx
        )

    def log(self, topic: str, data: bytes, log_time_ns: int) -> None:
        """Forward one serialized (CDR) message of an advertised topic; an unknown topic is ignored."""
        ch = self._channels.get(topic)
        if ch is None:
            return
        try:
            ch.log(bytes(data), log_time=int(log_time_ns))
            self.forwarded += 1
        except Exception:  # a viewer problem must never stop the caller (the recorder)
            self.errors += 1

    def close(self) -> None:
        """Stop the server (clients are disconnected); idempotent."""
        server, self._server = getattr(self, "_server", None), None
        if server is not None:
            server.stop()
