"""The worker side of a capture's lift test run off the serving process (``server.studio.lifts``).

A task is a plain picklable dict: the hand and object names of the live session's scene (and its ``table``), the
captured :class:`server.sim.session.SimState` and the :class:`server.sim.lift.LiftParams` to judge it with. The
worker builds that scene once (``build_scene`` of the same description and object the session was built from, so
the same compiled model) and keeps it, then runs :func:`server.sim.lift.lift_test` on the state: the same function
on the same model and state as a capture run inline, so the verdict is the same, bit for bit (MuJoCo is
deterministic on one thread; ``tests/test_capture_lift_async.py`` checks it).

A model proposal's judging (issue 29: ``POST /api/proposals``) runs here too, :func:`judge_proposal`: the task holds
the hand and object names, the server's scene fingerprint, the planned grasp (``ScriptedGrasp`` fields, plain
numpy, planned in the server by ``server.learn.sample.plan_grasp``: no torch here) and the lift params; the worker
runs :func:`server.sim.verdict.execute_and_judge` on its scene of that hand and object (no table, as
``server.learn.sample.grasp_scene``), the same function the server runs inline. The sampling before it runs here
too, ``server.learn.worker.sample_proposals`` (the CVAE's part, in server/learn: the simulator imports no learning
code) and ``plan_and_judge``, in these same worker processes and on the scenes kept here.

A capture's disturbance test (``UFG_CAPTURE_DISTURBANCE``, :func:`judge_capture`) runs here after its lift test.

Public: :func:`init_worker`, :func:`warm`, :func:`judge`, :func:`judge_capture`, :func:`judge_proposal`,
:func:`scene_for`.
"""

from __future__ import annotations

import hashlib
import math
import os
import threading
import time
from collections import OrderedDict
from typing import Any

import numpy as np

from server.core.config import get_settings
from server.robots import load_hand
from server.sim import build_scene
from server.sim.disturb import DisturbParams, disturbance_test
from server.sim.grasps import ScriptedGrasp
from server.sim.lift import LiftParams, lift_test
from server.sim.scene import Scene
from server.sim.session import SimState
from server.sim.verdict import execute_and_judge

_SCENES: OrderedDict[tuple[str, str, bool], Any] = OrderedDict()
SCENES_KEPT = 16  # compiled scenes a worker keeps (a few MB each), the least recently used one dropped first


def init_worker(env: dict[str, str], nice: int = 0) -> None:
    """Run once in each new worker: the server's ``UFG_*`` settings (its data folder: imported hands and objects),
    one math thread, and a lower CPU priority than the streams' (``nice``, 0 = the same)."""
    os.environ.update(env)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    if nice > 0:
        try:
            os.nice(int(nice))
        except OSError:
            pass

    get_settings(fresh=True)
    _exit_with_parent()


def _exit_with_parent(period_s: float = 0.5) -> None:
    """A worker whose server died (SIGKILL: no shutdown ran) ends within ``period_s`` instead of living on: it
    holds both ends of the pool's queues, so it would wait on them for good."""

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os._exit(0)

    threading.Thread(target=watch, name="ufg-lift-parent-watch", daemon=True).start()


def warm(scene: tuple[str, str, bool] | None = None) -> int:
    """Build ``scene``, ``(hand, object, table)``, when given, ahead of the first task (the simulator is imported
    with this module, by the pool's initializer);
    returns this worker's pid."""

    if scene is not None:
        _scene(*scene)
    return os.getpid()


def fingerprint(model: Any) -> str:
    """A short digest of a compiled model's sizes, masses and geom sizes: the worker's scene must be the live
    session's (a hand or object removed and imported again under its name would otherwise be judged on the old
    one)."""


    h = hashlib.sha1()
    h.update(np.array([model.nq, model.nv, model.nu, model.nbody, model.ngeom, model.nmesh], dtype=np.int64).tobytes())
    for arr in (model.body_mass, model.geom_size, model.geom_pos, model.opt.gravity):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def scene_for(hand: str, obj: str, want: str | None = None) -> Any:
    """This worker's kept scene of ``hand`` on ``obj`` (no table), checked against fingerprint ``want``."""
    return _scene(hand, obj, False, want)


class SceneMismatchError(RuntimeError):
    """The scene a worker builds is not the live session's (see :func:`fingerprint`)."""


def _scene(hand: str, obj: str, table: bool, want: str | None = None) -> Any:
    key = (hand, obj, bool(table))
    scene = _SCENES.get(key)
    if scene is not None and want is not None and fingerprint(scene.model) != want:
        _SCENES.pop(key)  # the store changed since it was built: build it again
        scene = None
    if scene is None:
        scene = build_scene(load_hand(hand), obj, table=bool(table))
        _SCENES[key] = scene
        while len(_SCENES) > SCENES_KEPT:
            _SCENES.popitem(last=False)
    else:
        _SCENES.move_to_end(key)
    if want is not None and fingerprint(scene.model) != want:
        raise SceneMismatchError(
            f"the lift worker's scene of {hand} on {obj} differs from the live session's (the hand or the object "
            "changed in the store since the session started): start a new session"
        )
    return scene


def judge(task: dict[str, Any]) -> dict[str, Any]:
    """The lift test of one captured state (and its disturbance test, when the task asks for one):
    :func:`judge_capture`'s verdict plus ``pid`` (the worker that ran it)."""
    scene = _scene(task["hand"], task["object"], task.get("table", False), task.get("fingerprint"))
    out = judge_capture(scene, task["state"], task["params"], task.get("disturbance"))
    out["pid"] = os.getpid()
    return out


def judge_capture(
    scene: Scene, state: SimState, params: LiftParams | None, disturbance: dict[str, Any] | None = None
) -> dict[str, Any]:
    """A captured state's verdict: ``LiftResult.to_dict()`` of :func:`server.sim.lift.lift_test`, and under
    ``disturbance`` :func:`disturbance_verdict`'s."""

    out = lift_test(scene, state, params).to_dict()
    out["disturbance"] = disturbance_verdict(scene, state, bool(out["passed"]), disturbance)
    return out


def disturbance_verdict(scene: Scene, state: SimState, lift_passed: bool,
                        disturbance: dict[str, Any] | None) -> dict[str, Any] | None:  # fmt: skip
    """The disturbance test of a captured state (:func:`server.sim.disturb.disturbance_test`,
    ``DisturbResult.to_dict()``; ``disturbance``: its :class:`~server.sim.disturb.DisturbParams` fields), run from
    the same state as the lift test when that passed (a grasp that drops its object under its own weight is not
    pushed, as in the dataset generator's judge, ``server.dataset.judge``); None when not run. The same function
    inline in a capture (``UFG_LIFT_WORKERS=0``) and in a worker, so both give the same verdict."""
    if disturbance is None or not lift_passed:
        return None

    out = disturbance_test(scene, state, DisturbParams(**disturbance)).to_dict()
    for key in ("translation_m", "rotation_deg"):  # a diverged push measures inf, which JSON cannot hold: unknown
        out[key] = {d: (v if math.isfinite(v) else None) for d, v in out[key].items()}
    return out


def judge_proposal(task: dict[str, Any]) -> Any:
    """Execute and judge one planned proposal: a :class:`server.sim.verdict.Verdict` (its record included)."""

    scene = _scene(task["hand"], task["object"], False, task.get("fingerprint"))
    return execute_and_judge(scene, ScriptedGrasp(**task["grasp"]), task["params"])
