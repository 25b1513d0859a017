"""No token in any log line (issue 25, finding 6): a real uvicorn server with its access log on and every logger at
DEBUG (uvicorn, websockets, the studio's own, the root), a stream opened with ``?token=``, one signed in by a
``{"token"}`` first message and sent a token mid-stream, HTTP calls with the bearer header, with ``?token=`` in the
query, with a wrong token and with a revoked one: every formatted line of every record is searched for every
token. The redaction itself (:mod:`server.api.logredact`) keeps the access log's argument layout."""

from __future__ import annotations

import json
import logging
import threading

import httpx
import pytest
import uvicorn
from api_harness import recorded_frames

from server.api.logredact import redact
from server.ws_socket import connect

LOGGERS = ("", "uvicorn", "uvicorn.error", "uvicorn.access", "uvicorn.asgi", "websockets", "ufg", "server", "httpx")


class Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []
        self.setFormatter(logging.Formatter("%(name)s %(levelname)s %(message)s"))

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


def test_redact_keeps_the_argument_layout():
    token = "ufg_" + "A1b2" * 10
    assert redact(f"GET /api/x?token={token}&frame=camera") == "GET /api/x?token=<redacted>&frame=camera"
    assert token not in redact(json.dumps({"token": token}))
    assert redact("no secrets here") == "no secrets here"
    from server.api import logredact

    logredact.install()
    record = logging.getLogRecordFactory()(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
        ("1.2.3.4", "GET", f"/s?token={token}", "1.1", 200), None,
    )  # fmt: skip
    assert isinstance(record.args, tuple) and len(record.args) == 5 and record.args[4] == 200
    assert token not in record.getMessage() and "token=<redacted>" in record.getMessage()


@pytest.fixture()
def logged_studio(tmp_path, monkeypatch):
    """The studio under uvicorn with the access log on and every logger at DEBUG, its lines collected."""
    from annotation_db.engine import session_scope
    from annotation_db.queries import create_user
    from server.api import create_app
    from server.api.server import free_port
    from server.core.config import get_settings

    monkeypatch.setenv("UFG_DATA_DIR", str(tmp_path))
    monkeypatch.setenv("UFG_VIEWER", "0")
    monkeypatch.delenv("UFG_DATABASE_URL", raising=False)
    app = create_app(get_settings(fresh=True), viewer=False)
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="debug", access_log=True, lifespan="on")
    server = uvicorn.Server(config)
    server.install_signal_handlers = lambda: None
    collect = Collect()
    saved = {}
    for name in LOGGERS:
        logger = logging.getLogger(name)
        saved[name] = logger.level
        logger.setLevel(logging.DEBUG)
        logger.addHandler(collect)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        while not server.started:
            assert thread.is_alive()
            threading.Event().wait(0.02)
        with session_scope(app.state.engine) as s:
            _, annotator = create_user(s, "ann", "annotator")
        yield app, f"127.0.0.1:{port}", {"admin": app.state.admin_token, "annotator": annotator}, collect
    finally:
        server.should_exit = True
        thread.join(20)
        for name in LOGGERS:
            logging.getLogger(name).removeHandler(collect)
            logging.getLogger(name).setLevel(saved[name])
        get_settings(fresh=True)


def test_no_token_in_any_log_line(logged_studio):
    _app, host, tokens, collect = logged_studio
    admin, annotator = tokens["admin"], tokens["annotator"]
    frames = recorded_frames()
    with httpx.Client(base_url=f"http://{host}", headers={"Authorization": f"Bearer {annotator}"}) as c:
        sid = c.post("/api/sessions", json={"hand": "inspire", "object": "bottle_small"}).json()["id"]
        assert c.get("/api/me").status_code == 200
        assert c.get(f"/api/grasps?token={annotator}").status_code == 200  # a token where it does not belong
        assert httpx.get(f"http://{host}/api/users?token={admin}", headers={"Authorization": f"Bearer {admin}"}
                         ).status_code == 200  # fmt: skip
        assert httpx.get(f"http://{host}/api/me", headers={"Authorization": "Bearer ufg_wrong_" + "x" * 30}
                         ).status_code == 401  # fmt: skip
    ws = connect(f"ws://{host}/api/sessions/{sid}/stream?token={annotator}&frame=camera")
    assert "hello" in json.loads(ws.recv(timeout=30))
    ws.send(json.dumps({"token": admin}))  # mid-stream: an error frame, and no log line holding it
    assert json.loads(ws.recv(timeout=30))["error"]["code"] == "already_signed_in"
    ws.send(json.dumps({"seq": 1, "keypoints": frames[0].tolist()}))
    assert json.loads(ws.recv(timeout=60))["seq"] == 1
    ws.close()
    ws = connect(f"ws://{host}/api/sessions/{sid}/stream")  # signed in by the first message
    ws.send(json.dumps({"token": annotator}))
    assert "hello" in json.loads(ws.recv(timeout=30))
    ws.close()
    with httpx.Client(base_url=f"http://{host}", headers={"Authorization": f"Bearer {admin}"}) as c:
        revoked = c.post("/api/users/ann/tokens", params={"revoke_others": "true"}).json()["token"]
        assert c.delete(f"/api/sessions/{sid}").status_code == 200
    assert httpx.get(f"http://{host}/api/me", headers={"Authorization": f"Bearer {annotator}"}).status_code == 401
    threading.Event().wait(0.5)  # the server's last lines (connection closed) are written
    lines = list(collect.lines)
    assert any("WebSocket" in line and "/stream" in line for line in lines), "uvicorn logged the streams"
    assert any("uvicorn.access" in line and "/api/grasps" in line for line in lines), "the access log is on"
    assert any("token=<redacted>" in line for line in lines)
    levels = {line.split()[1] for line in lines}
    assert {"INFO", "DEBUG"} <= levels, levels
    for token in (admin, annotator, revoked):
        leaked = [line for line in lines if token in line or token[4:24] in line]
        assert leaked == [], leaked[:3]
