"""The keypoint stream's WebSocket close codes (``/api/sessions/{id}/stream``, ``docs/api.md``): one list for the
server (:mod:`server.api.stream`), the Python clients (:mod:`server.client`) and the webcam page
(``web/js/capture.js``, kept equal by ``tests/test_stream_protocol.py``). No imports: the capture venv loads it."""

from __future__ import annotations

CLOSE_NORMAL = 1000
"""The client stopped the stream."""
CLOSE_GOING_AWAY = 1001
"""The session was closed by its owner (or the server shuts down)."""
CLOSE_UNAUTHORIZED = 4401
"""No token, or a token the studio does not accept."""
CLOSE_FORBIDDEN = 4403
"""The session belongs to another annotator."""
CLOSE_NOT_FOUND = 4404
"""No such live session (closed, expired, or the server restarted)."""
CLOSE_BUSY = 4409
"""Another connection is streaming to the session (after a drop the server frees it within its ping timeout)."""

FINAL: dict[int, str] = {
    CLOSE_NORMAL: "stopped",
    CLOSE_GOING_AWAY: "the session was closed",
    CLOSE_UNAUTHORIZED: "the token was not accepted: sign in again",
    CLOSE_FORBIDDEN: "this session belongs to another annotator",
    CLOSE_NOT_FOUND: "the session is not live any more (closed, or the server restarted): start a new one on the "
    "dashboard",
}
"""Closes after which connecting again cannot help, with what the webcam page tells the annotator. Any other close
(a network drop, 1006; a restarting proxy, 1012; :data:`CLOSE_BUSY` while the server still holds a dropped
connection) is worth reconnecting after, with backoff."""
