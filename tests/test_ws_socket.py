"""The single-thread WebSocket client (``server.ws_socket``) against a real ``websockets`` server on loopback:
text and binary messages, fragmented messages, pings answered, close codes, timeouts, refused handshakes."""

from __future__ import annotations

import socket
import threading

import pytest
from websockets.sync.server import serve

from server.client import StreamConnection, StudioError
from server.ws_socket import ConnectionClosedError, HandshakeError, connect


def _handler(ws):
    if ws.request.path == "/nohello":
        ws.send('{"seq": 1}')
    for message in ws:
        if message == "fragments":
            ws.send(["a" * 70_000, "b", "c"])  # one message in three frames
        elif message == "ping":
            ws.ping(b"x")
            ws.send("after ping")
        elif message == "binary":
            ws.send(bytes(range(256)))
        elif message == "close":
            ws.close(4001, "bye now")
            return
        else:
            ws.send(message)


@pytest.fixture()
def server_url():
    with serve(_handler, "127.0.0.1", 0, compression=None) as server:
        thread = threading.Thread(target=server.serve_forever, daemon=True)
        thread.start()
        port = server.socket.getsockname()[1]
        yield f"ws://127.0.0.1:{port}/"
        server.shutdown()


def test_messages_fragments_pings_and_close_code(server_url):
    ws = connect(server_url, open_timeout=10)
    ws.send("echo me")
    assert ws.recv(timeout=10) == "echo me"
    ws.send("fragments")
    assert ws.recv(timeout=10) == "a" * 70_000 + "bc"
    ws.send("binary")
    assert ws.recv(timeout=10) == bytes(range(256))
    ws.send("ping")
    assert ws.recv(timeout=10) == "after ping"
    with pytest.raises(TimeoutError):
        ws.recv(timeout=0.05)
    ws.send("close")
    with pytest.raises(ConnectionClosedError) as info:
        ws.recv(timeout=10)
    assert info.value.code == 4001 and info.value.reason == "bye now"
    assert ws.close_code == 4001
    with pytest.raises(ConnectionClosedError):
        ws.send("too late")
    ws.close()


def test_stream_connection_maps_errors_to_studio_errors(server_url):
    # the studio's stream client on this transport: a first message that is not hello is a protocol error
    with pytest.raises(StudioError) as info:
        StreamConnection(server_url + "nohello", open_timeout=5)
    assert info.value.code == "protocol"
    with pytest.raises(StudioError) as info:  # nothing at all within the timeout
        StreamConnection(server_url, open_timeout=0.5)
    assert info.value.code == "timeout"
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(StudioError) as info:
        StreamConnection(f"ws://127.0.0.1:{port}/x", open_timeout=5)
    assert info.value.code == "unreachable"


def test_refused_upgrade_and_wss_are_clear_errors():
    # an HTTP server that is not a WebSocket endpoint
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        port = srv.getsockname()[1]

        def answer():
            conn, _ = srv.accept()
            conn.recv(4096)
            conn.sendall(b"HTTP/1.1 404 Not Found\r\nContent-Length: 0\r\n\r\n")
            conn.close()

        threading.Thread(target=answer, daemon=True).start()
        with pytest.raises(HandshakeError, match="404"):
            connect(f"ws://127.0.0.1:{port}/nothing", open_timeout=10)
    with pytest.raises(HandshakeError, match="wss"):
        connect("wss://127.0.0.1:1/x", open_timeout=1)
