"""Crash safety: ``ufg serve`` killed with SIGKILL in the middle of concurrent captures and reviews. After a restart
on the same data folder every acknowledged capture and review is there, complete, and no grasp is half-written
(status, version and review history agree; SQLite's integrity check passes); a capture whose lift verdict had not
come is marked so at the restart, and the lift worker ends with the server."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from api_harness import recorded_frames, start_serve

from server.api.server import free_port
from server.client import StudioClient, StudioError

pytestmark = pytest.mark.slow


def _start(data: Path, port: int, log: Path) -> tuple[subprocess.Popen, str | None]:
    proc = start_serve(data, port, log)
    match = re.search(r"shown only this once:\s+(ufg_\S+)", log.read_text())
    return proc, match.group(1) if match else None


def test_sigkill_during_captures_and_reviews_loses_nothing_acknowledged(tmp_path):
    frames = recorded_frames()
    data, log = tmp_path / "data", tmp_path / "serve.log"
    port = free_port()
    proc, admin_token = _start(data, port, log)
    assert admin_token, log.read_text()
    assert "migrated the embedded SQLite" in log.read_text()
    url = f"http://127.0.0.1:{port}"
    try:
        admin = StudioClient(url, admin_token)
        tokens = {
            n: admin.request("POST", "/api/users", json={"name": n, "role": r})["token"]
            for n, r in (("ann1", "annotator"), ("ann2", "annotator"), ("rev", "reviewer"))
        }
        sessions = {}
        for name in ("ann1", "ann2"):
            client = StudioClient(url, tokens[name])
            sid = client.create_session("inspire", "bottle_small")["id"]
            with client.stream(sid) as st:
                for i in range(0, 150, 5):
                    assert "error" not in st.round_trip(i, frames[i])
            sessions[name] = (client, sid)

        captured: list[int] = []
        reviewed: list[tuple[int, int, str]] = []  # (grasp, version after, status)
        lock = threading.Lock()
        stop = threading.Event()

        def annotate(name: str) -> None:
            client, sid = sessions[name]
            while not stop.is_set():
                try:
                    g = client.capture(sid)
                except StudioError:
                    return  # the server is gone
                with lock:
                    captured.append(g["id"])

        def review() -> None:
            client = StudioClient(url, tokens["rev"])
            while not stop.is_set():
                try:
                    pending = client.request("GET", "/api/grasps", params={"status": "pending", "limit": 5})[
                        "items"
                    ]
                    for g in pending:
                        decision = "accept" if g["id"] % 2 else "reject"
                        try:
                            r = client.request(
                                "POST",
                                f"/api/grasps/{g['id']}/{decision}",
                                json={"version": g["version"], "note": f"crash test {g['id']}"},
                            )
                        except StudioError as exc:
                            if exc.status == 409:
                                continue
                            raise
                        with lock:
                            reviewed.append((g["id"], r["version"], r["status"]))
                except StudioError:
                    return

        threads = [threading.Thread(target=annotate, args=(n,)) for n in sessions] + [
            threading.Thread(target=review) for _ in range(2)
        ]
        for t in threads:
            t.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with lock:
                if len(captured) >= 12 and len(reviewed) >= 6:
                    break
            time.sleep(0.05)
        workers = [int(p) for t in Path(f"/proc/{proc.pid}/task").glob("*/children") for p in t.read_text().split()]
        assert workers, "the server has its lift worker process"
        os.kill(proc.pid, signal.SIGKILL)  # in the middle of requests
        proc.wait(30)
        deadline = time.monotonic() + 10  # its lift workers end with it (they watch their parent)
        while any(Path(f"/proc/{w}").exists() for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(Path(f"/proc/{w}").exists() for w in workers), "a lift worker outlived its server"
        stop.set()
        for t in threads:
            t.join(60)
        with lock:
            acked_captures, acked_reviews = list(captured), list(reviewed)
        assert len(acked_captures) >= 12 and len(acked_reviews) >= 6
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)

    db = data / "ufg.sqlite3"
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    finally:
        con.close()

    proc, again = _start(data, port, tmp_path / "serve2.log")
    try:
        assert again is None  # no second admin on restart
        admin = StudioClient(url, admin_token)
        for gid in acked_captures:
            g = admin.request("GET", f"/api/grasps/{gid}")
            assert g["hand"] == "inspire" and len(g["joint_values"]) == len(g["joint_names"]) > 0
            assert np.asarray(g["human_keypoints"]).shape == (21, 3)
            assert g["force_closure"] is not None
            # its lift verdict came before the kill, or the restart marked it as never come (never left pending)
            assert g["lift_state"] in ("done", "error"), g["lift_state"]
            if g["lift_state"] == "done":
                assert g["lift_passed"] is not None
            else:
                assert g["lift_passed"] is None and "server stopped before" in g["lift_error"], g["lift_error"]
            assert len(g["contact_positions"]) == len(g["contact_bodies"])
        for gid, version, status in acked_reviews:
            g = admin.request("GET", f"/api/grasps/{gid}")
            assert g["version"] >= version
            assert any(r["grasp_version"] == version - 1 for r in g["reviews"])
            if g["version"] == version:
                assert g["status"] == status
        # nothing half-written: every grasp's status and version agree with its review history
        page = admin.request("GET", "/api/grasps", params={"limit": 1000})
        for item in page["items"]:
            g = admin.request("GET", f"/api/grasps/{item['id']}")
            assert g["version"] == 1 + len(g["reviews"])
            if g["reviews"]:
                last = g["reviews"][-1]["decision"]
                assert g["status"] == ("accepted" if last == "accept" else "rejected")
            else:
                assert g["status"] == "pending"
        assert {g["id"] for g in page["items"]} >= set(acked_captures)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)
