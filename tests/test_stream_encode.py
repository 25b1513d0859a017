"""The stream's reply encoder (``server.api.stream.encode``): msgspec's text where it equals ``json.dumps``'s, an
error reply for a non-finite number wherever it is, a contact's ``"part": null`` kept as it is."""

from __future__ import annotations

import json

import pytest
from api_harness import recorded_frames

from server.api.stream import encode
from server.studio.sessions import FrameUpdate, KeypointFrame, build_pipeline


@pytest.fixture(scope="module")
def replies() -> list[dict]:
    """Real replies: the recorded frames through the Inspire hand on the small bottle (contacts off its parts)."""
    frames = recorded_frames()
    pipe = build_pipeline("inspire", "bottle_small")
    out = []
    for seq, kp in enumerate(frames[:320]):
        out.append(FrameUpdate(1, KeypointFrame(seq=seq, keypoints=kp), pipe.process(kp), 0.5, 0).to_message())
    return out


def _with_contacts(replies: list[dict]) -> list[dict]:
    chosen = [m for m in replies if any(c["part"] is None for c in m.get("contacts", []))]
    assert chosen, "no reply with a contact off the object's parts in the recording"
    return chosen


def test_replies_encode_as_json_dumps_does(replies):
    for message in replies:
        text = encode(message)
        assert json.loads(text) == json.loads(json.dumps(message, allow_nan=False))
    assert '"part":null' in encode(_with_contacts(replies)[0])


@pytest.mark.parametrize("where", ["epsilon", "q", "contact_pos", "u"])
def test_a_non_finite_value_is_an_error_reply_even_beside_part_nulls(replies, where):
    message = json.loads(json.dumps(_with_contacts(replies)[0]))  # a deep copy
    if where == "epsilon":
        message["epsilon"] = float("nan")
    elif where == "q":
        message["q"][next(iter(message["q"]))] = float("inf")
    elif where == "contact_pos":
        message["contacts"][0]["pos"][1] = float("-inf")
    else:
        message["u"][0] = float("nan")
    reply = json.loads(encode(message))
    assert reply == {
        "seq": message["seq"],
        "error": {"code": "non_finite", "reason": "the simulation produced a non-finite value"},
    }


def test_null_in_a_name_or_a_missing_seq_still_encodes_exactly(replies):
    message = json.loads(json.dumps(_with_contacts(replies)[0]))
    message["contacts"][0]["hand_body"] = "null_link"  # the text "null" inside a string
    assert json.loads(encode(message)) == message
    error = {"seq": None, "error": {"code": "bad_json", "reason": "not JSON"}}
    assert json.loads(encode(error)) == error
