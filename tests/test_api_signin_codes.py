"""One-time sign-in codes for the 3-D viewer (``POST /api/me/viewer-code``, ``server.studio.signin_codes``): issued to a
signed-in token, redeemed once by the viewer for that token, expired after their time, bounded in number; a code
never outlives what its token may do (a revoked token's code signs nobody in)."""

from __future__ import annotations

import pytest
from api_harness import running_studio

from annotation_db.queries import AuthError
from server.studio.signin_codes import ALPHABET, SignInCodes, looks_like_code


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_code_stands_for_its_token_once():
    codes = SignInCodes()
    code = codes.issue("ufg_secret")
    assert len(code) == 9 and code[4] == "-" and all(c in ALPHABET for c in code.replace("-", ""))
    assert looks_like_code(code)
    assert codes.redeem(code) == "ufg_secret"
    with pytest.raises(AuthError, match=r"unknown, used or expired"):
        codes.redeem(code)
    assert len(codes) == 0


def test_codes_are_typed_loosely_but_not_guessed():
    codes = SignInCodes()
    code = codes.issue("ufg_a")
    typed = " " + code.replace("-", " ").lower() + " "
    assert looks_like_code(typed) and codes.redeem(typed) == "ufg_a"
    other = codes.issue("ufg_b")
    wrong = ("A" if other[0] != "A" else "B") + other[1:]
    with pytest.raises(AuthError, match=wrong):
        codes.redeem(wrong)
    assert codes.redeem(other) == "ufg_b"  # a wrong guess does not use up the real code
    distinct = {codes.issue("ufg_c") for _ in range(500)}
    assert len(distinct) == 500


def test_codes_expire():
    clock = FakeClock()
    codes = SignInCodes(ttl_s=120, clock=clock)
    old = codes.issue("ufg_old")
    clock.t += 119.0
    fresh = codes.issue("ufg_fresh")
    clock.t += 1.0  # old one's 120 s are over
    with pytest.raises(AuthError, match="expired"):
        codes.redeem(old)
    assert codes.redeem(fresh) == "ufg_fresh"


def test_the_number_of_codes_held_is_bounded():
    codes = SignInCodes(max_codes=3)
    issued = [codes.issue(f"ufg_{i}") for i in range(5)]
    assert len(codes) == 3
    for code in issued[:2]:  # the oldest went first
        with pytest.raises(AuthError):
            codes.redeem(code)
    assert [codes.redeem(c) for c in issued[2:]] == ["ufg_2", "ufg_3", "ufg_4"]


def test_what_looks_like_a_code():
    assert looks_like_code("ABCD-EFGH") and looks_like_code("abcdefgh") and looks_like_code("abcd efgh")
    assert not looks_like_code("ufg_" + "x" * 40)  # an API token
    assert not looks_like_code("ABCD-EFG")  # too short
    assert not looks_like_code("ABCD-EFG0")  # 0 is not in the alphabet (looks like O)
    assert not looks_like_code("")
    with pytest.raises(AuthError):
        SignInCodes().issue("")


def test_viewer_code_route_signs_the_viewer_in_as_its_user(tmp_path):
    from server.viewer import actions

    with running_studio(tmp_path) as studio:
        state = studio.app.state
        with studio.http() as anon:
            r = anon.post("/api/me/viewer-code")
            assert r.status_code == 401 and r.json()["error"]["code"] == "unauthorized"
        with studio.http(token="ufg_not_a_token") as bad:
            assert bad.post("/api/me/viewer-code").status_code == 401
        assert len(state.signin_codes) == 0, "refused requests hold no code"

        with studio.http("reviewer") as c:
            r = c.post("/api/me/viewer-code")
        assert r.status_code == 201, r.text
        body = r.json()
        assert body["user"] == "reviewer" and body["expires_in_s"] == 120
        assert studio.tokens["reviewer"] not in r.text, "the reply never repeats the token"
        token = actions.redeem(state, body["code"].lower())
        assert token == studio.tokens["reviewer"]
        user = actions.signed_in(state, token)
        assert (user.name, user.role) == ("reviewer", "reviewer")
        with pytest.raises(AuthError, match="unknown, used or expired"):
            actions.redeem(state, body["code"])
        # a plain token passes through unchanged (pasting the token still works)
        assert actions.redeem(state, f"  {studio.tokens['annotator']} ") == studio.tokens["annotator"]

        # a code never does more than its token: revoked after the code was issued, the sign-in fails
        with studio.http("annotator") as c:
            code = c.post("/api/me/viewer-code").json()["code"]
        with studio.http("admin") as admin:
            assert admin.delete("/api/users/annotator/tokens").json()["revoked"] == 1
        with pytest.raises(AuthError, match="revoked"):
            actions.signed_in(state, actions.redeem(state, code))
