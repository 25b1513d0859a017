"""Stream fuzz on a real server (issue 25, finding 2): junk that used to drop the WebSocket (1006, no close frame) now
gets an error frame and the next good frame is processed: JSON nested 1000 and 100000 deep, a coordinate or ``t``
written as a 400-digit integer, ``{"token": ...}`` mid-stream, and wrong types everywhere. The connection is the
project's own client (:mod:`server.ws_socket`), which tells a close frame (a code) from a dropped connection (none).
The figures (junk messages tried / answered with an error / dropped streams / good frames lost) print as one JSON
line (``pytest -s``)."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from api_harness import recorded_frames, running_studio

from server.ws_socket import ConnectionClosedError, connect


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with running_studio(tmp_path_factory.mktemp("stream-fuzz")) as st:
        yield st


def _good(seq: int, kp: np.ndarray) -> str:
    return json.dumps({"seq": seq, "t": seq / 30, "keypoints": np.asarray(kp).tolist()})


def _junk(kp: list) -> list[tuple[str | bytes, str]]:
    """(message, the error code it must get)."""
    big = "1" * 400
    deep_kp = json.dumps({"seq": 5, "keypoints": "[" * 2000 + "]" * 2000})
    return [
        ("[" * 1000 + "]" * 1000, "bad_json"),
        ("[" * 100000 + "]" * 100000, "bad_json"),
        ('{"a":' * 5000 + "1" + "}" * 5000, "bad_json"),
        ('{"seq": 7, "keypoints": ' + "[" * 3000 + "]" * 3000 + "}", "bad_json"),
        (deep_kp, "shape"),
        ('{"seq": 7, "keypoints": [[' + big + ", 0, 0]" + ", [0, 0, 0]" * 20 + "]}", "nan"),
        ('{"seq": 7, "t": ' + big + ', "keypoints": ' + json.dumps(kp) + "}", "bad_time"),
        ('{"seq": 7, "t": -' + big + ', "keypoints": ' + json.dumps(kp) + "}", "bad_time"),
        ('{"seq": ' + big + ', "keypoints": ' + json.dumps(kp) + "}", "bad_seq"),
        ('{"seq": 7, "t": 1e999, "keypoints": ' + json.dumps(kp) + "}", "bad_time"),
        (json.dumps({"token": "ufg_" + "x" * 40}), "already_signed_in"),
        (json.dumps({"token": 12345}), "already_signed_in"),
        (json.dumps({"seq": "7", "keypoints": kp}), "bad_seq"),
        (json.dumps({"seq": 7.5, "keypoints": kp}), "bad_seq"),
        (json.dumps({"seq": True, "keypoints": kp}), "bad_seq"),
        (json.dumps({"seq": -1, "keypoints": kp}), "bad_seq"),
        (json.dumps({"seq": 7, "keypoints": "x" * 5000}), "shape"),
        (json.dumps({"seq": 7, "keypoints": [["a", "b", "c"]] * 21}), "shape"),
        (json.dumps({"seq": 7, "keypoints": [[0, 0]] * 21}), "shape"),
        (json.dumps({"seq": 7, "keypoints": [{"x": 0}] * 21}), "shape"),
        (json.dumps({"seq": 7, "keypoints": None}), "shape"),
        (json.dumps({"seq": 7, "t": "now", "keypoints": kp}), "bad_time"),
        (json.dumps({"seq": 7, "t": [1], "keypoints": kp}), "bad_time"),
        (json.dumps({"seq": 7, "keypoints": kp, "frame": 5}), "bad_frame_name"),
        (json.dumps({"seq": 7, "keypoints": kp, "frame": "x" * 10000}), "bad_frame_name"),
        (json.dumps({"seq": 7, "keypoints": kp, "handedness": ["left"]}), "handedness"),
        (json.dumps({"config": "x"}), "bad_config"),
        (json.dumps({"config": {"frame": {"a": 1}}}), "bad_frame_name"),
        ('{"seq": 7, "keypoints": [[NaN, 0, 0]' + ", [0, 0, 0]" * 20 + "]}", "nan"),
        ("null", "bad_frame"),
        ("[]", "bad_frame"),
        ("12", "bad_frame"),
        ('"text"', "bad_frame"),
        ("{", "bad_json"),
        ("\x00" * 64, "bad_json"),
        ("x" * (1 << 20 + 1), "too_large"),
        (b"\x00" * 255, "shape"),
        (b"\x00" * 100000, "shape"),
        (struct.pack("<I63f", 9, *([float("nan")] * 63)), "nan"),
    ]


def test_junk_gets_an_error_frame_and_the_next_good_frame_is_processed(studio):
    frames = recorded_frames()
    kp = frames[0].tolist()
    sid = studio.new_session()
    ws = connect(f"{studio.ws_url}/api/sessions/{sid}/stream?token={studio.tokens['annotator']}")
    tally = {"figure": "hardening_stream", "tried": 0, "error_frames": 0, "dropped_streams": 0, "good_lost": 0}
    try:
        assert "hello" in json.loads(ws.recv(timeout=30))
        seq = 100
        for message, code in _junk(kp):
            tally["tried"] += 1
            ws.send(message)
            reply = json.loads(ws.recv(timeout=30))
            assert "error" in reply, (str(message)[:80], reply)
            assert reply["error"]["code"] == code, (str(message)[:80], reply)
            assert len(json.dumps(reply)) < 1000, "an error reply does not echo the junk back"
            assert "ufg_" not in json.dumps(reply)
            tally["error_frames"] += 1
            seq += 1
            ws.send(_good(seq, frames[seq % len(frames)]))
            good = json.loads(ws.recv(timeout=60))
            if "error" in good or good.get("seq") != seq:
                tally["good_lost"] += 1
            assert good.get("seq") == seq and "error" not in good, good
    except ConnectionClosedError as exc:
        tally["dropped_streams"] += 1
        raise AssertionError(f"the stream dropped ({exc.code}: {exc.reason}) after {tally}") from None
    finally:
        print(json.dumps(tally))
        ws.close()
    assert tally["tried"] == tally["error_frames"] >= 35 and tally["good_lost"] == 0


@pytest.mark.parametrize(
    "first",
    ["[" * 1000 + "]" * 1000, json.dumps({"token": 12345}), json.dumps({"token": ["ufg_x"]}), "1" * 5000,
     json.dumps({"token": "x" * 100000})],
)
def test_junk_instead_of_a_token_closes_with_4401_not_a_drop(studio, first):
    sid = studio.new_session("annotator2")
    ws = connect(f"{studio.ws_url}/api/sessions/{sid}/stream")
    try:
        ws.send(first)
        with pytest.raises(ConnectionClosedError) as info:
            ws.recv(timeout=30)
        assert info.value.code == 4401, info.value
        assert "ufg_" not in info.value.reason
    finally:
        ws.close()
        with studio.http("annotator2") as c:
            c.delete(f"/api/sessions/{sid}")
