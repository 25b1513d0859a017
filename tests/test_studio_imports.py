"""Importing the application layer's light modules loads no MuJoCo (issue 26): MuJoCo is imported where a function
steps a scene (``server.studio.sessions``, ``capture``, the lift workers), not because a module sits in the same
package (``server/studio/__init__.py`` resolves its re-exports on first use; ``lifts`` imports the workers' side
when a pool starts). One fresh interpreter imports them one by one and names the first that pulled MuJoCo in."""

from __future__ import annotations

import subprocess
import sys

from conftest import REPO_ROOT

LIGHT = ("server.studio", "server.studio.auth", "server.studio.review", "server.studio.views",
         "server.studio.core", "server.studio.calibrations", "server.studio.signin_codes",
         "server.studio.parts_watch", "server.studio.session_reaper", "server.studio.backup_schedule",
         "server.studio.periodic", "server.studio.lifts", "server.studio.proposal_jobs",
         "server.studio.proposals")  # fmt: skip

PROBE = """
import importlib, sys
for name in sys.argv[1:]:
    importlib.import_module(name)
    if "mujoco" in sys.modules:
        print("mujoco loaded by", name)
        break
else:
    print("no mujoco")
"""


def test_light_studio_modules_load_no_mujoco():
    out = subprocess.run([sys.executable, "-c", PROBE, *LIGHT], cwd=REPO_ROOT, capture_output=True, text=True,
                         timeout=120, check=True).stdout.splitlines()  # fmt: skip
    assert out == ["no mujoco"], out


def test_the_packages_re_exports_resolve_on_first_use():
    import server.studio
    from server.studio.state import open_studio

    assert server.studio.open_studio is open_studio
    assert {name for name in server.studio.__all__ if getattr(server.studio, name, None) is None} == set()
