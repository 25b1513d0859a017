"""Deployment and the server CLI: docker-compose.yml / Dockerfile checked, ``ufg users``, ``ufg serve`` refusing an
un-migrated database, ``ufg replay`` of the real recording against a real server, ``ufg capture`` without its extra."""

from __future__ import annotations

import importlib.util
import json
import re

import pytest
import yaml
from api_harness import RECORDING, running_studio, start_serve
from conftest import REPO_ROOT, require_shared

from server.cli import main


def test_docker_compose_is_a_studio_on_a_healthy_postgres():
    doc = yaml.safe_load((REPO_ROOT / "docker-compose.yml").read_text())
    services = doc["services"]
    pg, studio = services["postgres"], services["studio"]
    assert pg["image"].startswith("postgres:")
    assert "pg_isready" in " ".join(pg["healthcheck"]["test"])
    volume = pg["volumes"][0].split(":")
    assert volume[1] == "/var/lib/postgresql/data" and volume[0] in doc["volumes"]
    assert studio["depends_on"]["postgres"]["condition"] == "service_healthy"
    env = studio["environment"]
    url = env["UFG_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://") and "@postgres:5432/" in url
    assert pg["environment"]["POSTGRES_DB"] == url.rsplit("/", 1)[1]
    command = " ".join(studio["command"])
    assert re.search(r"ufg db upgrade\s*&&.*ufg serve", command), command  # migrations on start, then serve
    assert "--host 0.0.0.0" in command
    ports = {p.split(":")[-1] for p in studio["ports"]}
    assert ports == {"8000", "8080"}
    assert any(v.endswith(":/data") for v in studio["volumes"]) and env["UFG_DATA_DIR"] == "/data"
    assert studio["build"] == "."
    assert any(
        v.endswith(":/backups") for v in studio["volumes"]
    )  # where `ufg db backup` writes in the container
    major = pg["image"].split(":")[1].split(".")[0]
    dockerfile = (REPO_ROOT / "Dockerfile").read_text()
    assert f"postgresql-client-{major}" in dockerfile  # pg_dump refuses a server newer than itself


def test_dockerfile_installs_the_project_in_place():
    text = (REPO_ROOT / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.11", text, re.MULTILINE)
    assert "pip install -e ." in text  # assets/ are read from the source tree
    copies = [line.split()[1:-1] for line in text.splitlines() if line.startswith("COPY ")]
    sources = [names for names in copies if not names[0].startswith("--from=")]
    for names in sources:
        for name in names:
            assert name == "." or (REPO_ROOT / name).exists(), name
    ignored = (REPO_ROOT / ".dockerignore").read_text().split()
    for private in (".venv", "data", ".git"):
        assert private in ignored, private  # never bake the venv, the studio's data or history into the image
    assert re.search(r'^CMD \["ufg", "serve"', text, re.MULTILINE)
    # the polar search's C library is built in a stage with a compiler and copied in, never the host's build
    assert re.search(r"^FROM python:3\.11 AS polar$", text, re.MULTILINE)
    assert "RUN make polar" in text
    assert ["--from=polar", "/src/server/grasp/_polar.so"] in copies
    assert "server/grasp/_polar.so" in ignored


def test_users_cli_prints_a_working_token(ufg_env, capsys):
    assert main(["users", "add", "carol", "--role", "reviewer"]) == 0
    out = capsys.readouterr().out
    token = out.strip().splitlines()[-1]
    assert token.startswith("ufg_") and "shown only this once" in out
    from annotation_db.engine import make_engine, session_scope
    from annotation_db.queries import authenticate

    engine = make_engine()
    with session_scope(engine) as s:
        assert authenticate(s, token).name == "carol"
    engine.dispose()
    assert main(["users", "add", "carol", "--role", "reviewer"]) == 2  # taken
    assert "already exists" in capsys.readouterr().err
    assert main(["users", "list", "--json"]) == 0
    assert [u["name"] for u in json.loads(capsys.readouterr().out)] == ["carol"]
    assert main(["users", "token", "carol", "--revoke-others"]) == 0
    new = capsys.readouterr().out.strip().splitlines()[-1]
    with session_scope(make_engine()) as s:
        assert authenticate(s, new).name == "carol"
        with pytest.raises(Exception, match="revoked"):
            authenticate(s, token)
    assert main(["users", "disable", "nobody"]) == 2


def test_replay_cli_goes_on_after_the_network_drops(tmp_path, capsys):
    """``ufg replay`` of the real recording; the server resets the stream's connection a second in: the CLI says it
    lost the stream, reopens it and replays on from the first frame after the last one answered, into the same
    session, to the end; the summary counts the reopen; exit 0."""
    import threading
    import time

    from api_harness import drop_stream_connections

    recording = require_shared(*RECORDING)
    with running_studio(tmp_path / "data") as studio:
        registry = studio.app.state.sessions
        args = ["replay", str(recording), "--url", studio.url, "--token", studio.tokens["annotator"], "--hand",
                "inspire", "--object", "bottle_small", "--rate", "120", "--json"]  # fmt: skip
        result: list[int] = []
        runner = threading.Thread(target=lambda: result.append(main(args)))
        runner.start()
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not any(s.frames_processed >= 100 for s in registry.list()):
            time.sleep(0.02)
        (live,) = registry.list()
        assert drop_stream_connections(studio.server) == 1
        runner.join(120)
        assert result == [0]
        captured = capsys.readouterr()
        assert "stream lost (" in captured.err and "reconnecting in 1 s (attempt 1)" in captured.err, (
            captured.err
        )
        assert "stream open again: replaying from frame " in captured.err, captured.err
        out = captured.out.strip().splitlines()
        summary = json.loads(out[-1])
        assert summary["session"] == live.id and summary["reconnects"] == 1 and summary["errors"] == 0
        assert summary["sent"] == 621 + summary["resent"], summary
        seqs = [json.loads(line)["seq"] for line in out if line.startswith('{"seq"')]
        assert seqs == sorted(set(seqs)) and seqs[-1] == 620
        assert len(seqs) + live.frames_dropped >= 621
        assert live.closed and len(registry) == 0  # closed at the end as usual


def test_serve_refuses_an_unmigrated_external_database(ufg_env, monkeypatch, capsys):
    monkeypatch.setenv("UFG_DATABASE_URL", f"sqlite:///{ufg_env / 'other.sqlite3'}")
    from server.core.config import get_settings

    get_settings(fresh=True)
    assert main(["serve", "--no-viewer", "--port", "1"]) == 2
    assert "ufg db upgrade" in capsys.readouterr().err


def test_replay_cli_streams_the_real_recording(tmp_path, capsys):
    recording = require_shared(*RECORDING)
    with running_studio(tmp_path / "data") as studio:
        code = main(
            [
                "replay",
                str(recording),
                "--url",
                studio.url,
                "--token",
                studio.tokens["annotator"],
                "--hand",
                "inspire",
                "--object",
                "bottle_small",
                "--rate",
                "0",
                "--json",
            ]
        )
        out = capsys.readouterr().out.strip().splitlines()
        assert code == 0
        summary = json.loads(out[-1])
        assert summary["sent"] == 621 and summary["replies"] == 621 and summary["errors"] == 0
        assert summary["latency_ms_p50"] > 0 and summary["frames_per_s"] > 0
        per_frame = [json.loads(line) for line in out if line.startswith('{"seq"')]
        assert len(per_frame) == 621 and all("force_closure" in x for x in per_frame)
        assert len(studio.app.state.sessions) == 0  # closed at the end (no --keep)
        bad = tmp_path / "junk.npy"
        bad.write_bytes(b"not numpy")
        assert (
            main(
                [
                    "replay",
                    str(bad),
                    "--url",
                    studio.url,
                    "--token",
                    "t",
                    "--hand",
                    "inspire",
                    "--object",
                    "bottle_small",
                ]
            )
            == 2
        )
        assert (
            main(
                [
                    "replay",
                    str(recording),
                    "--url",
                    studio.url,
                    "--token",
                    "ufg_wrong",
                    "--hand",
                    "inspire",
                    "--object",
                    "bottle_small",
                ]
            )
            == 2
        )
        assert "401" in capsys.readouterr().err


@pytest.mark.skipif(
    importlib.util.find_spec("mediapipe") is not None, reason="the capture extra is installed"
)
def test_capture_without_the_extra_says_how_to_install_it(capsys, monkeypatch):
    monkeypatch.setenv("UFG_CAPTURE_PYTHON", "")  # as if `make capture-venv` was never run
    assert (
        main(["capture", "--camera", "0", "--token", "t", "--hand", "inspire", "--object", "bottle_small"])
        == 2
    )
    err = capsys.readouterr().err
    assert "make capture-venv" in err and "mediapipe" in err.lower()


def test_links_browsers_follow_are_never_the_wildcard_address(monkeypatch):
    """``--host 0.0.0.0`` (docker, a LAN) must not put http://0.0.0.0 into the links the pages and the viewer show
    to browsers on other machines: this machine's name is used, or UFG_PUBLIC_URL / UFG_VIEWER_PUBLIC_URL."""
    import socket

    from server.core.config import Settings

    local = Settings(host="127.0.0.1", port=8000)
    assert local.api_public_url == "http://127.0.0.1:8000"
    assert local.viewer_url_for(8081) == "http://127.0.0.1:8081"
    everywhere = Settings(host="0.0.0.0", port=8000)
    assert everywhere.browser_host == socket.gethostname() != "0.0.0.0"
    assert everywhere.api_public_url == f"http://{socket.gethostname()}:8000"
    proxied = Settings(
        host="0.0.0.0", public_url="https://studio.lab.org/", viewer_public_url="https://viewer.lab.org/"
    )
    assert proxied.api_public_url == "https://studio.lab.org"
    assert proxied.viewer_url_for(8080) == "https://viewer.lab.org"
    monkeypatch.setenv("UFG_PUBLIC_URL", "https://ufg.example")
    assert Settings().api_public_url == "https://ufg.example"


@pytest.mark.parametrize("built", [True, False])
def test_serve_says_when_force_closure_runs_without_the_polar_library(tmp_path, built):
    """``ufg serve`` prints one note when the compiled polar search (``make polar``) is not loaded, and none when it
    is: a real server, started as the console script would, the library hidden from it in the second case."""
    import sys

    from server.api.server import free_port
    from server.grasp import polar

    if built and not polar.AVAILABLE:
        pytest.skip(f"{polar.LIBRARY.name} is not built here (CI builds it: see tests/test_grasp_polar.py)")
    hide = "" if built else "polar.AVAILABLE = False; "
    code = f"import sys; from server.grasp import polar; {hide}from server.cli import main; sys.exit(main(sys.argv[1:]))"
    log = tmp_path / "serve.log"
    proc = start_serve(tmp_path / "data", free_port(), log, launcher=[sys.executable, "-c", code])
    proc.terminate()
    proc.wait(timeout=30)
    notes = [line for line in log.read_text().splitlines() if line.startswith("note: ") and "make polar" in line]
    if built:
        assert notes == [], log.read_text()
    else:
        want = (
            f"note: {polar.LIBRARY.name} is not built (`make polar` with a C compiler): force closure gives the "
            "same answers, ~2.5x slower"
        )
        assert notes == [want], log.read_text()
