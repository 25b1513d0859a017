"""The live keypoint stream on a real server with the real recorded hand: replies, binary frames, fuzzing (every bad
frame gets an error and the next good frame works), out-of-order rejection, one owner per session, auth close codes,
newest-frame-wins under load."""

from __future__ import annotations

import json
import re
import struct
import time

import numpy as np
import pytest
from api_harness import recorded_frames, running_studio
from conftest import REPO_ROOT

from server import stream_codes
from server.client import (
    FINAL_CLOSES,
    RETRY_S,
    StreamConnection,
    StudioClient,
    StudioError,
    reopen_after_loss,
    replay,
)


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("stream")) as s:
        yield s


@pytest.fixture(scope="module")
def frames():
    return recorded_frames()


def _stream(studio, session_id: int, who: str = "annotator", query: str = "") -> StreamConnection:
    return StreamConnection(
        f"{studio.ws_url}/api/sessions/{session_id}/stream?token={studio.tokens[who]}{query}"
    )


def _closed_with(url: str, first: str | None = None) -> tuple[int | None, str]:
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    with connect(url, open_timeout=30) as ws:
        if first is not None:
            ws.send(first)
        try:
            ws.recv(timeout=30)
        except ConnectionClosed as exc:
            return exc.rcvd.code, exc.rcvd.reason
    return None, ""


def test_reply_per_frame_has_the_documented_fields(studio, frames):
    sid = studio.new_session()
    with _stream(studio, sid) as st:
        assert st.hello["session"] == sid and st.hello["hand"] == "inspire"
        assert st.hello["binary_frame"]["bytes"] == 256
        joints = st.hello["joint_names"]
        reply = None
        for i in range(0, 120, 4):
            reply = st.round_trip(i, frames[i], t=i / 30)
            assert "error" not in reply, reply
        assert set(reply) >= {
            "seq",
            "q",
            "u",
            "base_pose",
            "contacts",
            "force_closure",
            "epsilon",
            "latency_ms",
            "functional",
        }
        assert reply["seq"] == 116 and list(reply["q"]) == joints
        assert len(reply["u"]) == len(st.hello["actuator_names"])
        assert len(reply["base_pose"]["pos"]) == 3 and len(reply["base_pose"]["quat_wxyz"]) == 4
        assert np.isclose(np.linalg.norm(reply["base_pose"]["quat_wxyz"]), 1.0, atol=1e-6)
        assert 0 < reply["latency_ms"] < 5000
        assert isinstance(reply["force_closure"], bool) and reply["epsilon"] >= 0
        for c in reply["contacts"]:
            assert np.isclose(np.linalg.norm(c["normal"]), 1.0, atol=1e-6)
            assert c["part"] in (None, "cap")  # the bottle's one functional part
        on = {}
        for c in reply["contacts"]:
            if c["part"]:
                on.setdefault(c["part"], []).append(c["finger"])
        assert {k: sorted(set(v)) for k, v in on.items()} == {
            k: sorted(v) for k, v in reply["functional"].items()
        }
    live = studio.app.state.sessions.get(sid)
    assert live.frames_processed == 30


def test_binary_frames_match_json_frames(studio, frames):
    """The same frames sent as JSON to one session and as 256-byte binary to another give the same joints."""
    a, b = studio.new_session(), studio.new_session()
    with _stream(studio, a) as sa, _stream(studio, b) as sb:
        for i in range(0, 60, 3):
            kp = frames[i].astype(np.float32).astype(float)  # what the binary form carries
            ra = sa.round_trip(i, kp)
            rb = sb.round_trip(i, frames[i], binary=True)
        assert ra["seq"] == rb["seq"] == 57
        assert np.allclose(list(ra["q"].values()), list(rb["q"].values()), atol=1e-9)


def test_fuzzed_frames_get_errors_and_the_stream_goes_on(studio, frames):
    sid = studio.new_session()
    good = frames[10].tolist()
    bad_frames = [
        ("bad_json", "this is not json"),
        ("bad_json", '{"seq": 1, "keypoints": [[0,0,0]'),
        ("bad_frame", json.dumps([1, 2, 3])),
        ("bad_seq", json.dumps({"seq": "one", "keypoints": good})),
        ("bad_seq", json.dumps({"seq": -4, "keypoints": good})),
        ("shape", json.dumps({"seq": 5, "keypoints": good[:20]})),
        ("shape", json.dumps({"seq": 6, "keypoints": [p + [0.0] for p in good]})),
        ("shape", json.dumps({"seq": 7, "keypoints": [["a", "b", "c"]] * 21})),
        ("shape", json.dumps({"seq": 8})),
        ("nan", json.dumps({"seq": 9, "keypoints": [[float("nan"), 0, 0]] + good[1:]})),
        ("nan", json.dumps({"seq": 10, "keypoints": [[float("inf"), 0, 0]] + good[1:]})),
        (
            "nan",
            '{"seq": 11, "keypoints": [[1e999, 0, 0]'
            + "".join(f",[{x},{y},{z}]" for x, y, z in good[1:])
            + "]}",
        ),
        ("bad_time", json.dumps({"seq": 12, "keypoints": good, "t": "now"})),
        ("handedness", json.dumps({"seq": 13, "keypoints": good, "handedness": "both"})),
        ("bad_frame_name", json.dumps({"seq": 14, "keypoints": good, "frame": "mars"})),
        ("too_large", json.dumps({"seq": 15, "keypoints": good, "pad": "x" * (10 * 1024 * 1024)})),
        ("too_large", b"\x00" * (10 * 1024 * 1024)),
        ("shape", b"\x01\x02\x03"),
        ("nan", struct.pack("<I63f", 16, *([float("nan")] * 63))),
    ]
    with _stream(studio, sid) as st:
        assert "error" not in st.round_trip(0, frames[0])
        for code, payload in bad_frames:
            st.send_raw(payload)
            msg = st.recv(60)
            assert msg.get("error", {}).get("code") == code, (code, msg)
            assert msg["error"]["reason"]
            # the next good frame still works
            seq = 100 + bad_frames.index((code, payload))
            reply = st.round_trip(seq, frames[seq % len(frames)])
            assert "error" not in reply and reply["seq"] == seq, reply
        # keypoints the pipeline rejects (a degenerate hand: all points equal) give a 'keypoints' error frame
        reply = st.round_trip(500, np.zeros((21, 3)))
        assert reply["error"]["code"] == "keypoints" and reply["seq"] == 500
        assert "error" not in st.round_trip(501, frames[200])
    # the server is still healthy
    with studio.http() as c:
        assert c.get("/api/health").json()["status"] == "ok"


def test_out_of_order_seq_is_rejected_not_processed(studio, frames):
    sid = studio.new_session()
    live = studio.app.state.sessions.get(sid)
    with _stream(studio, sid) as st:
        assert st.round_trip(10, frames[10])["seq"] == 10
        processed = live.frames_processed
        for old in (10, 3):
            st.send(old, frames[old])
            msg = st.recv()
            assert msg["error"]["code"] == "out_of_order" and msg["seq"] == old
        assert live.frames_processed == processed
        assert st.round_trip(11, frames[11])["seq"] == 11


def test_one_owner_per_session_and_auth_close_codes(studio, frames):
    sid = studio.new_session("annotator")
    base = f"{studio.ws_url}/api/sessions/{sid}/stream"
    assert _closed_with(base, first=json.dumps({"seq": 0, "keypoints": frames[0].tolist()}))[0] == 4401
    assert _closed_with(base, first=json.dumps({"token": "ufg_wrong"}))[0] == 4401
    assert _closed_with(f"{base}?token=ufg_bogus")[0] == 4401
    assert _closed_with(f"{base}?token={studio.tokens['annotator2']}")[0] == 4403
    assert _closed_with(f"{base}?token={studio.tokens['reviewer']}")[0] == 4403
    assert (
        _closed_with(f"{studio.ws_url}/api/sessions/999999/stream?token={studio.tokens['annotator']}")[0]
        == 4404
    )
    with _stream(studio, sid) as owner:
        code, reason = _closed_with(f"{base}?token={studio.tokens['annotator']}")
        assert code == 4409 and "already" in reason
        assert "error" not in owner.round_trip(0, frames[0])  # the owner is unaffected
    # once the owner left, the session can be streamed to again
    with _stream(studio, sid) as again:
        assert "error" not in again.round_trip(1, frames[1])


def test_token_in_the_first_message(studio, frames):
    from websockets.sync.client import connect

    sid = studio.new_session()
    with connect(f"{studio.ws_url}/api/sessions/{sid}/stream", open_timeout=30) as ws:
        ws.send(json.dumps({"token": studio.tokens["annotator"]}))
        assert "hello" in json.loads(ws.recv(timeout=30))
        ws.send(json.dumps({"seq": 0, "keypoints": frames[0].tolist()}))
        assert json.loads(ws.recv(timeout=30))["seq"] == 0


def test_closing_the_session_closes_its_stream(studio, frames):
    sid = studio.new_session()
    with _stream(studio, sid) as st:
        st.round_trip(0, frames[0])
        with studio.http("annotator") as c:
            assert c.delete(f"/api/sessions/{sid}").status_code == 200
        with pytest.raises(StudioError) as info:
            for _ in range(20):
                st.recv(10)
        assert info.value.code == "closed_1001"


def test_newest_frame_wins_under_load(studio, frames):
    """Frames sent much faster than the pipeline runs: stale ones are dropped, the last one is always processed,
    replies come in increasing seq order and latency stays bounded."""
    sid = studio.new_session()
    live = studio.app.state.sessions.get(sid)
    slow = live.pipeline.process

    def process(*args, **kwargs):  # a slower machine: 5 ms per frame
        time.sleep(0.005)
        return slow(*args, **kwargs)

    live.pipeline.process = process
    with _stream(studio, sid) as st:
        for i in range(300):
            st.send(i, frames[i])
        seqs = []
        while True:
            msg = st.recv(30)
            assert "error" not in msg, msg
            seqs.append(msg["seq"])
            if msg["seq"] == 299:
                break
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    # every frame was either processed or dropped as stale; most were dropped; the newest one was processed
    assert live.frames_processed + live.frames_dropped == 300
    assert live.frames_dropped > 150 and len(seqs) <= live.frames_processed
    assert msg["dropped"] == live.frames_dropped


def test_replay_client_paced_and_full_speed(studio, frames):
    client = StudioClient(studio.url, studio.tokens["annotator"])
    session = client.create_session("inspire", "bottle_small")
    with client.stream(session["id"]) as st:
        stats = replay(st, frames[:90], rate=90)
        assert stats.sent == 90 and stats.replies + stats.dropped == 90 and stats.errors == 0
        assert 0.9 <= stats.wall_s < 10
        fast = replay(st, frames[90:180], rate=None, start_seq=90)
        assert fast.replies == 90 and len(fast.latency_ms) == 90
    client.close_session(session["id"])
    client.close()


def test_replay_reopens_a_dropped_stream_and_resumes_after_the_last_answer(studio, frames):
    """The network drops mid-replay (the server resets the stream's TCP connection): ``replay`` with ``reopen`` says
    so, reopens after a second and goes on from the first frame after the last one answered, into the same session;
    every frame is answered (or dropped as stale by the server) and the pacing goes on after the gap."""
    from api_harness import drop_stream_connections

    client = StudioClient(studio.url, studio.tokens["annotator"])
    session = client.create_session("inspire", "bottle_small")
    live = studio.app.state.sessions.get(session["id"])
    seqs: list[int] = []
    lines: list[str] = []

    def on_reply(msg: dict) -> None:
        if "q" in msg:
            seqs.append(msg["seq"])
            if len(seqs) == 30:
                assert drop_stream_connections(studio.server) == 1

    with client.stream(session["id"]) as st:
        stats = replay(st, frames[:90], rate=60, on_reply=on_reply, reopen=lambda: client.stream(session["id"]),
                       log=lines.append)  # fmt: skip
    assert stats.reconnects == 1 and stats.errors == 0, lines
    assert lines[0].startswith("stream lost (") and lines[0].endswith("reconnecting in 1 s (attempt 1)"), (
        lines
    )
    assert lines[1].startswith("stream open again: replaying from frame "), lines
    resumed = int(lines[1].split("frame ")[1].split()[0])
    assert 30 <= resumed < 90 and seqs[29] < resumed and max(seqs) == 89
    # answered in order, none twice, none skipped (but the stale ones the server dropped)
    assert seqs == sorted(set(seqs)) and len(seqs) + live.frames_dropped >= 90
    assert stats.sent == 90 + stats.resent and stats.wall_s >= RETRY_S[0] + 89 / 60 * 0.9
    client.close_session(session["id"])
    client.close()


def test_replay_stops_when_the_session_is_closed_under_it(studio, frames):
    """A close that reopening cannot mend (the session was closed: 1001) ends the replay at once, no retries."""
    client = StudioClient(studio.url, studio.tokens["annotator"])
    session = client.create_session("inspire", "bottle_small")
    lines: list[str] = []

    def on_reply(msg: dict) -> None:
        if msg.get("seq") == 10:
            client.close_session(session["id"])

    with client.stream(session["id"]) as st, pytest.raises(StudioError) as info:
        replay(st, frames[:90], rate=60, on_reply=on_reply, reopen=lambda: client.stream(session["id"]),
               log=lines.append)  # fmt: skip
    assert info.value.code == "closed_1001" and lines == []
    client.close()


def test_reopen_gives_up_after_the_time_allowed():
    """Every try fails (the studio unreachable): 1, 2, 4, 8, 10, 10 ... s between tries, then the last error, saying
    how long the stream was down; a final error from a try (the token refused) ends it at once."""
    waits: list[float] = []
    lines: list[str] = []

    def unreachable():
        raise StudioError("cannot open the stream: refused", code="unreachable")

    lost = StudioError("stream lost: reset", code="closed_None")
    with pytest.raises(StudioError) as info:
        reopen_after_loss(lost, unreachable, give_up_s=40, log=lines.append, sleep=waits.append)
    assert waits == [1.0, 2.0, 4.0, 8.0, 10.0, 10.0] and len(lines) == 6
    assert info.value.code == "unreachable" and "down for 35 s, giving up" in str(info.value)
    assert "refused" in str(info.value) and lines[-1].endswith("reconnecting in 10 s (attempt 6)")

    def refused():
        raise StudioError("stream closed by the server (4401: bad token)", code="closed_4401")

    with pytest.raises(StudioError) as info:
        reopen_after_loss(lost, refused, give_up_s=40, log=lines.append, sleep=waits.append)
    assert info.value.code == "closed_4401" and waits[-1] == 1.0 and len(waits) == 7
    with pytest.raises(StudioError) as info:  # a final loss is not retried at all
        reopen_after_loss(
            StudioError("closed", code="closed_1001"), unreachable, 40, lines.append, waits.append
        )
    assert info.value.code == "closed_1001" and len(waits) == 7


def test_the_webcam_page_and_the_python_clients_give_up_on_the_same_close_codes():
    """``web/js/capture.js`` keeps its own table of final close codes (the page is plain JS): it must say what
    ``server/stream_codes.py`` says, or the page and ``ufg replay`` / ``ufg capture`` part ways on when to retry."""
    js = (REPO_ROOT / "web" / "js" / "capture.js").read_text()
    table = re.search(r"const FINAL_CLOSES = \{(.*?)\};", js, re.DOTALL)
    assert table, "capture.js has no FINAL_CLOSES table"
    entries = {int(code): text for code, text in re.findall(r'(\d+): "([^"]*)"', table.group(1))}
    assert entries == stream_codes.FINAL
    assert FINAL_CLOSES == tuple(f"closed_{code}" for code in entries)
    retry = re.search(r"const RETRY_S = \[([^\]]*)\];", js)
    assert retry and tuple(float(x) for x in retry.group(1).split(",")) == RETRY_S
    assert stream_codes.CLOSE_BUSY not in entries  # a busy session is worth retrying
