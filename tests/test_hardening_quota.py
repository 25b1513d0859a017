"""Quotas and lockouts (issue 25, findings 7-9), on a real server: one annotator cannot take every live session
(``UFG_MAX_SESSIONS_PER_USER``) and admins are never refused by the server-wide cap; the last active admin cannot be
demoted, disabled or left without tokens (409 ``last_admin``); viewer sign-in codes are limited per connection and
per code (:class:`server.studio.signin_codes.SignInCodes`, and through the viewer's own sign-in action)."""

from __future__ import annotations

import types

import pytest
from api_harness import running_studio

from annotation_db.queries import AuthError
from server.studio.signin_codes import (
    FAILURE_WINDOW_S,
    MAX_CLIENT_FAILURES,
    MAX_CODE_FAILURES,
    SignInCodes,
    TooManyAttemptsError,
)


@pytest.fixture(scope="module")
def studio(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("UFG_MAX_SESSIONS", "3")
        mp.setenv("UFG_MAX_SESSIONS_PER_USER", "2")
        with running_studio(tmp_path_factory.mktemp("quota")) as st:
            yield st


def _start(studio, who: str):
    with studio.http(who) as c:
        return c.post("/api/sessions", json={"hand": "inspire", "object": "bottle_small"})


def test_one_annotator_cannot_lock_everyone_out_and_admins_never_are(studio):
    opened = []
    try:
        for _ in range(2):
            r = _start(studio, "annotator")
            assert r.status_code == 201, r.text
            opened.append(("annotator", r.json()["id"]))
        r = _start(studio, "annotator")
        assert r.status_code == 409 and r.json()["error"]["code"] == "too_many_sessions_per_user", r.text
        assert "UFG_MAX_SESSIONS_PER_USER=2" in r.json()["error"]["message"]
        r = _start(studio, "annotator2")  # someone else still gets one: the server's 3rd
        assert r.status_code == 201, r.text
        opened.append(("annotator2", r.json()["id"]))
        r = _start(studio, "reviewer")  # the server is full
        assert r.status_code == 409 and r.json()["error"]["code"] == "too_many_sessions", r.text
        r = _start(studio, "admin")  # but an admin is never refused by the global cap
        assert r.status_code == 201, r.text
        opened.append(("admin", r.json()["id"]))
        assert len(studio.app.state.sessions) == 4
        with studio.http("admin") as c:  # the refused attempts left no live session behind
            live = c.get("/api/sessions").json()["items"]
        assert sorted(s["id"] for s in live) == sorted(i for _, i in opened)
        who, first = opened.pop(0)  # one closed: its owner may start another
        with studio.http(who) as c:
            assert c.delete(f"/api/sessions/{first}").status_code == 200
        r = _start(studio, "annotator")
        assert r.status_code == 409 and r.json()["error"]["code"] == "too_many_sessions", r.text  # admin's counts
    finally:
        for who, sid in opened:
            with studio.http(who) as c:
                c.delete(f"/api/sessions/{sid}")


def test_the_last_active_admin_is_protected(studio):
    with studio.http("admin") as c:
        for body in ({"role": "annotator"}, {"role": "reviewer"}, {"active": False}):
            r = c.patch("/api/users/admin", json=body)
            assert r.status_code == 409 and r.json()["error"]["code"] == "last_admin", r.text
        r = c.delete("/api/users/admin/tokens")
        assert r.status_code == 409 and r.json()["error"]["code"] == "last_admin", r.text
        assert c.get("/api/users").status_code == 200, "the admin still administers"
        r = c.post("/api/users/admin/tokens", params={"revoke_others": "true"})  # a replaced token is fine
        assert r.status_code == 201
        studio.tokens["admin"] = r.json()["token"]
    with studio.http("admin") as c:
        assert c.patch("/api/users/reviewer", json={"role": "admin"}).status_code == 200
    try:
        with studio.http("reviewer") as c:  # two admins: one may step down
            r = c.patch("/api/users/admin", json={"role": "reviewer"})
            assert r.status_code == 200, r.text
            r = c.patch("/api/users/reviewer", json={"active": False})  # now the only admin again
            assert r.status_code == 409 and r.json()["error"]["code"] == "last_admin"
            r = c.delete("/api/users/reviewer/tokens")
            assert r.status_code == 409
            assert c.delete("/api/users/annotator2/tokens").status_code == 200  # others' tokens: as before
            studio.tokens.pop("annotator2")
    finally:
        with studio.http("reviewer") as c:
            assert c.patch("/api/users/admin", json={"role": "admin"}).status_code == 200
        with studio.http("admin") as c:
            assert c.patch("/api/users/reviewer", json={"role": "reviewer"}).status_code == 200


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


def test_signin_codes_are_limited_per_connection():
    clock = Clock()
    codes = SignInCodes(clock=clock)
    real = codes.issue("ufg_token_of_ana")
    for i in range(MAX_CLIENT_FAILURES):
        with pytest.raises(AuthError) as info:
            codes.redeem(f"AAAA-AAA{'ABCDE'[i]}", client="tab-1")
        assert not isinstance(info.value, TooManyAttemptsError)
    with pytest.raises(TooManyAttemptsError) as info:  # even the right code, from this connection, for now
        codes.redeem(real, client="tab-1")
    assert info.value.code == "too_many_attempts" and "wait" in str(info.value)
    assert codes.redeem(real, client="tab-2") == "ufg_token_of_ana"  # another tab is not held back
    clock.now += FAILURE_WINDOW_S + 1
    again = codes.issue("ufg_token_of_ana")
    assert codes.redeem(again, client="tab-1") == "ufg_token_of_ana"  # the window passed


def test_signin_codes_die_after_too_many_wrong_guesses_from_anyone():
    codes = SignInCodes(clock=Clock())
    real = codes.issue("ufg_token_of_ana")
    for i in range(MAX_CODE_FAILURES):  # one guess per connection: the per-connection limit never trips
        with pytest.raises(AuthError):
            codes.redeem(f"BBBB-{i:04d}".replace("0", "A").replace("1", "B"), client=f"tab-{i}")
    with pytest.raises(AuthError) as info:
        codes.redeem(real, client="tab-ana")
    assert not isinstance(info.value, TooManyAttemptsError) and "unknown, used or expired" in str(info.value)
    fresh = codes.issue("ufg_token_of_ana")  # a new code works
    assert codes.redeem(fresh, client="tab-ana") == "ufg_token_of_ana"


def test_the_viewers_sign_in_is_limited_per_viewer_connection(studio):
    """300 wrong codes from one viewer tab (the probe): after the first few every try is refused, the real code
    included, while another tab signs in with it."""
    from server.viewer import actions

    state = types.SimpleNamespace(signin_codes=SignInCodes(), engine=studio.app.state.engine)
    real = state.signin_codes.issue(studio.tokens["annotator"])
    refused = {"too_many_attempts": 0, "unauthorized": 0}
    for i in range(300):
        guess = "".join("ABCDEFGHJK"[int(d)] for d in f"{i:08d}")
        with pytest.raises(AuthError) as info:
            actions.redeem(state, guess, client=("viewer", 1))
        refused[info.value.code] += 1
    assert refused == {"unauthorized": MAX_CLIENT_FAILURES, "too_many_attempts": 300 - MAX_CLIENT_FAILURES}
    with pytest.raises(TooManyAttemptsError):
        actions.redeem(state, real, client=("viewer", 1))
    token = actions.redeem(state, real, client=("viewer", 2))
    assert actions.signed_in(state, token).name == "annotator"
