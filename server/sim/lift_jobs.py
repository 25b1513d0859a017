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
too, :func:`sample_proposals`: the CVAE (torch, one thread, this niced process) draws the ``n`` latents in one call,
then each is planned into a ``ScriptedGrasp`` (the torch forward kinematics of ``plan_grasp``) and judged by its own
:func:`plan_and_judge` task, so the serving process runs neither torch nor the planning beside its live streams,
and the first verdict is in after one plan. The worker keeps the models it loaded (weights
checked against the request's ``weights_sha256``: a model retrained meanwhile is refused, not used).

Public: :func:`init_worker`, :func:`warm`, :func:`judge`, :func:`judge_proposal`, :func:`sample_proposals`,
:func:`plan_and_judge`.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from typing import Any

_SCENES: OrderedDict[tuple[str, str, bool], Any] = OrderedDict()
SCENES_KEPT = 16  # compiled scenes a worker keeps (a few MB each), the least recently used one dropped first
_MODELS: OrderedDict[tuple[str, str], tuple[Any, dict]] = OrderedDict()
MODELS_KEPT = 2  # synthesis models a worker keeps loaded (with their encoded hands and objects)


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
    from server.core.config import get_settings

    get_settings(fresh=True)
    _exit_with_parent()


def _exit_with_parent(period_s: float = 0.5) -> None:
    """A worker whose server died (SIGKILL: no shutdown ran) ends within ``period_s`` instead of living on: it
    holds both ends of the pool's queues, so it would wait on them for good."""
    import threading
    import time

    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(period_s)
        os._exit(0)

    threading.Thread(target=watch, name="ufg-lift-parent-watch", daemon=True).start()


def warm(scene: tuple[str, str, bool] | None = None) -> int:
    """Import the simulator (and build ``scene``, ``(hand, object, table)``, when given) ahead of the first task;
    returns this worker's pid."""
    import server.sim.lift  # noqa: F401 (the imports a first lift test would pay for)

    if scene is not None:
        _scene(*scene)
    return os.getpid()


def fingerprint(model: Any) -> str:
    """A short digest of a compiled model's sizes, masses and geom sizes: the worker's scene must be the live
    session's (a hand or object removed and imported again under its name would otherwise be judged on the old
    one)."""
    import hashlib

    import numpy as np

    h = hashlib.sha1()
    h.update(np.array([model.nq, model.nv, model.nu, model.nbody, model.ngeom, model.nmesh], dtype=np.int64).tobytes())
    for arr in (model.body_mass, model.geom_size, model.geom_pos, model.opt.gravity):
        h.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


class SceneMismatchError(RuntimeError):
    """The scene a worker builds is not the live session's (see :func:`fingerprint`)."""


def _scene(hand: str, obj: str, table: bool, want: str | None = None) -> Any:
    key = (hand, obj, bool(table))
    scene = _SCENES.get(key)
    if scene is not None and want is not None and fingerprint(scene.model) != want:
        _SCENES.pop(key)  # the store changed since it was built: build it again
        scene = None
    if scene is None:
        from server.robots import load_hand
        from server.sim import build_scene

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
    """The lift test of one captured state: ``LiftResult.to_dict()`` plus ``pid`` (the worker that ran it)."""
    from server.sim.lift import lift_test

    scene = _scene(task["hand"], task["object"], task.get("table", False), task.get("fingerprint"))
    result = lift_test(scene, task["state"], task["params"])
    out = result.to_dict()
    out["pid"] = os.getpid()
    return out


def judge_proposal(task: dict[str, Any]) -> Any:
    """Execute and judge one planned proposal: a :class:`server.sim.verdict.Verdict` (its record included)."""
    from server.sim.grasps import ScriptedGrasp
    from server.sim.verdict import execute_and_judge

    scene = _scene(task["hand"], task["object"], False, task.get("fingerprint"))
    return execute_and_judge(scene, ScriptedGrasp(**task["grasp"]), task["params"])


class ModelChangedError(RuntimeError):
    """The stored model's weights are not the ones the request was checked against (retrained meanwhile)."""


def _model(name: str, weights_sha256: str) -> tuple[Any, dict]:
    key = (name, weights_sha256)
    if key not in _MODELS:
        import torch

        from server.learn.train import load_model

        torch.set_num_threads(1)  # this worker's one core: the streams keep the others
        loaded = load_model(name)
        if loaded.info.get("weights_sha256") != weights_sha256:
            raise ModelChangedError(f"model {name!r} was retrained while the proposals were asked for: ask again")
        for old in [k for k in _MODELS if k[0] == name]:
            del _MODELS[old]
        _MODELS[key] = (loaded, {})
        while len(_MODELS) > MODELS_KEPT:
            _MODELS.popitem(last=False)
    _MODELS.move_to_end(key)
    return _MODELS[key]


def warm_model(name: str, weights_sha256: str) -> int:
    """Import torch and load the model ahead of a first proposal (a page that shows Propose asks for it)."""
    _model(name, weights_sha256)
    return os.getpid()


def sample_proposals(task: dict[str, Any]) -> dict[str, Any]:
    """Sample ``task["n"]`` grasps of ``hand`` on ``object`` from the model (``model``, ``weights_sha256``) with
    ``seed``: one CVAE call (:func:`server.learn.sample.sample_grasps`). ``{pos, R, theta, latent, sample_s,
    fingerprint}`` (plain numpy, the object frame; ``fingerprint``: this worker's scene of the hand and object, which
    the judging tasks carry so a worker with another build of it refuses them). Each is planned and judged by its
    own :func:`plan_and_judge` task, so the first verdict comes after one plan and one judging, not ``n`` plans."""
    from server.learn.sample import sample_grasps

    loaded, cache = _model(task["model"], task["weights_sha256"])
    hand, obj = task["hand"], task["object"]
    prop = sample_grasps(loaded, hand, obj, int(task["n"]), int(task["seed"]), cache)
    scene = _scene(hand, obj, False)
    return {"pos": prop.pos, "R": prop.R, "theta": prop.theta, "latent": prop.latent, "sample_s": prop.time_s,
            "fingerprint": fingerprint(scene.model), "pid": os.getpid()}  # fmt: skip


def plan_and_judge(task: dict[str, Any]) -> Any:
    """Plan one sampled proposal (``pos``, ``R``, ``theta`` of :func:`sample_proposals`; the model's forward
    kinematics, :func:`server.learn.sample.plan_grasp`) in this worker's scene and judge it as
    :func:`judge_proposal`: its :class:`server.sim.verdict.Verdict`."""
    from server.learn.sample import plan_grasp, sample_grasps
    from server.sim.verdict import execute_and_judge

    loaded, cache = _model(task["model"], task["weights_sha256"])
    hand, obj = task["hand"], task["object"]
    if ("hand", hand) not in cache:  # sampled by another worker: this one builds the hand's assets
        sample_grasps(loaded, hand, obj, 1, 0, cache)
    scene = _scene(hand, obj, False, task.get("fingerprint"))
    grasp = plan_grasp(scene, cache[("hand", hand)], task["pos"], task["R"], task["theta"])
    return execute_and_judge(scene, grasp, task["params"])
