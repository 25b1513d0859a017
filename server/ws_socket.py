"""A WebSocket client connection driven in the calling thread: websockets' sans-I/O protocol over a plain socket.

``websockets.sync`` reads the socket in a background thread and hands each message to the caller through a queue:
on this 2-core machine that hand-off costs ~0.4 ms per reply at 60 frames/s (the reader thread wakes on an idle
core, then wakes the caller), a third of the stream's round trip outside the pipeline. Here the thread that calls
:meth:`WebSocketConnection.recv` reads the socket itself (``select`` with the caller's timeout), so a reply costs
one wake-up. The ``websockets`` package still does the protocol (handshake, framing, masking, ping/pong, close).

Not thread-safe: one thread sends and receives (the paced ``replay`` interleaves both, waiting in :meth:`recv`
until the next send time). Public: :class:`WebSocketConnection`, :class:`ConnectionClosedError`, :func:`connect`.
"""

from __future__ import annotations

import select
import socket
import time

from websockets.client import ClientProtocol
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.protocol import State
from websockets.uri import parse_uri


class ConnectionClosedError(Exception):
    """The server closed the connection (``code``/``reason`` of its close frame; ``code`` None when it sent none)."""

    def __init__(self, code: int | None, reason: str) -> None:
        super().__init__(f"connection closed ({code}: {reason})")
        self.code = code
        self.reason = reason


class HandshakeError(Exception):
    """The server refused the WebSocket upgrade (an HTTP error, or not a WebSocket endpoint)."""


class WebSocketConnection:
    """One client WebSocket. Use :func:`connect`."""

    def __init__(self, sock: socket.socket, protocol: ClientProtocol) -> None:
        self._sock = sock
        self._protocol = protocol
        self._fragments: list[bytes | bytearray | memoryview] = []  # wsproto's Message.data
        self._fragment_opcode: Opcode | None = None
        self._pending: list[str | bytes] = []  # whole messages already read off the socket

    # -- sending -----------------------------------------------------------------------------------------------
    def send(self, message: str | bytes) -> None:
        """Send a text (``str``) or binary (``bytes``) message."""
        if self._protocol.state is not State.OPEN:
            raise ConnectionClosedError(*self._close_info())
        if isinstance(message, str):
            self._protocol.send_text(message.encode())
        else:
            self._protocol.send_binary(bytes(message))
        self._flush()

    def _flush(self) -> None:
        for data in self._protocol.data_to_send():
            if data:
                self._sock.sendall(data)
            else:  # the protocol asks for the write side to be closed (after a close handshake)
                try:
                    self._sock.shutdown(socket.SHUT_WR)
                except OSError:
                    pass

    # -- receiving ---------------------------------------------------------------------------------------------
    def _read(self, timeout: float | None) -> list | None:
        """Wait up to ``timeout`` s (None: forever) for bytes, feed them (or the end of the stream) to the protocol,
        send what it answers (pongs, the reply to a close) and return the events it parsed; None on timeout."""
        ready, _, _ = select.select([self._sock], [], [], timeout)
        if not ready:
            return None
        try:
            data = self._sock.recv(1 << 16)
        except (ConnectionResetError, BrokenPipeError):
            data = b""
        if data:
            self._protocol.receive_data(data)
        else:
            self._protocol.receive_eof()
        events = self._protocol.events_received()
        self._flush()
        return events

    def recv(self, timeout: float | None = None) -> str | bytes:
        """The next message (``str`` for text, ``bytes`` for binary). Raises :class:`TimeoutError` when none came
        within ``timeout`` seconds (None = wait forever), :class:`ConnectionClosedError` when the server closed."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._pending:
            if self._protocol.state is State.CLOSED:
                raise ConnectionClosedError(*self._close_info())
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                raise TimeoutError("no message within the timeout")
            events = self._read(left)
            if events is not None:
                self._collect(events)
        return self._pending.pop(0)

    def _collect(self, events: list) -> None:
        """Whole text / binary messages out of parsed ``events`` into the pending queue (fragments joined)."""
        for event in events:
            if not isinstance(event, Frame):
                continue
            if event.opcode in (Opcode.TEXT, Opcode.BINARY):
                self._fragment_opcode = event.opcode
                self._fragments = [event.data]
            elif event.opcode is Opcode.CONT and self._fragment_opcode is not None:
                self._fragments.append(event.data)
            else:
                continue  # ping / pong / close: the protocol answers them
            if event.fin:
                data = b"".join(self._fragments)
                self._pending.append(data.decode() if self._fragment_opcode is Opcode.TEXT else data)
                self._fragments, self._fragment_opcode = [], None

    # -- closing -----------------------------------------------------------------------------------------------
    def _close_info(self) -> tuple[int | None, str]:
        rcvd = self._protocol.close_rcvd
        return (int(rcvd.code), rcvd.reason) if rcvd is not None else (None, "")

    @property
    def close_code(self) -> int | None:
        """The server's close code once it closed (None while open or when it sent no close frame)."""
        rcvd = self._protocol.close_rcvd
        return int(rcvd.code) if rcvd is not None else None

    def close(self, timeout: float = 2.0) -> None:
        """Close handshake (waits up to ``timeout`` s for the server's close frame), then the socket."""
        try:
            if self._protocol.state is State.OPEN:
                self._protocol.send_close(1000)
                self._flush()
            deadline = time.monotonic() + timeout
            while self._protocol.state is not State.CLOSED and time.monotonic() < deadline:
                events = self._read(max(0.0, deadline - time.monotonic()))
                if events is None:
                    break
                self._collect(events)
        except OSError:
            pass
        finally:
            self._sock.close()


def connect(
    url: str, open_timeout: float = 30.0, max_size: int | None = 16 * 1024 * 1024
) -> WebSocketConnection:
    """Open ``url`` (``ws://host:port/path?query``; ``wss`` is not supported). Raises :class:`OSError` when the
    host cannot be reached, :class:`HandshakeError` when the server refuses the upgrade, :class:`TimeoutError`."""
    uri = parse_uri(url)
    if uri.secure:
        raise HandshakeError(
            "wss:// is not supported by this client: use ws:// (the studio serves plain HTTP)"
        )
    deadline = time.monotonic() + open_timeout
    sock = socket.create_connection((uri.host, uri.port), timeout=open_timeout)
    try:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(None)
        protocol = ClientProtocol(uri, max_size=max_size)
        protocol.send_request(protocol.connect())
        conn = WebSocketConnection(sock, protocol)
        conn._flush()
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(
                    f"no WebSocket handshake from {uri.host}:{uri.port} within {open_timeout} s"
                )
            events = conn._read(left)
            if events is None:
                continue
            if protocol.handshake_exc is not None:
                raise HandshakeError(str(protocol.handshake_exc)) from None
            if any(isinstance(e, Response) for e in events):
                conn._collect(events)  # frames that came in the same packet as the handshake response
                return conn
            if protocol.state is State.CLOSED:
                raise HandshakeError("the server closed the connection during the WebSocket handshake")
    except BaseException:
        sock.close()
        raise
