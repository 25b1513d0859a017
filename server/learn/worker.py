"""The synthesis model's part of a model proposal's work in a lift worker process (``server.studio.lifts``, issue 29).

:func:`sample_proposals`: the CVAE (torch, one thread, in the niced worker) draws a request's ``n`` latents in one call;
then each is planned into a ``ScriptedGrasp`` (the torch forward kinematics of ``plan_grasp``) and judged by its own
:func:`plan_and_judge` task (``server.sim.verdict.execute_and_judge`` on the worker's kept scene,
``server.sim.lift_jobs.scene_for``), so the serving process runs neither torch nor the planning beside its live
streams, and the first verdict is in after one plan. The worker keeps the models it loaded (their weights checked
against the request's ``weights_sha256``: a model retrained meanwhile is refused, :class:`ModelChangedError`).

Public: :func:`warm_model`, :func:`sample_proposals`, :func:`plan_and_judge`, :class:`ModelChangedError`.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from typing import Any

from server.sim.lift_jobs import fingerprint, scene_for
from server.sim.verdict import execute_and_judge

_MODELS: OrderedDict[tuple[str, str], tuple[Any, dict]] = OrderedDict()
MODELS_KEPT = 2  # synthesis models a worker keeps loaded (with their encoded hands and objects)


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
    scene = scene_for(hand, obj)
    return {"pos": prop.pos, "R": prop.R, "theta": prop.theta, "latent": prop.latent, "sample_s": prop.time_s,
            "fingerprint": fingerprint(scene.model), "pid": os.getpid()}  # fmt: skip


def plan_and_judge(task: dict[str, Any]) -> Any:
    """Plan one sampled proposal (``pos``, ``R``, ``theta`` of :func:`sample_proposals`; the model's forward
    kinematics, :func:`server.learn.sample.plan_grasp`) in this worker's scene and judge it as
    :func:`judge_proposal`: its :class:`server.sim.verdict.Verdict`."""
    from server.learn.sample import plan_grasp, sample_grasps

    loaded, cache = _model(task["model"], task["weights_sha256"])
    hand, obj = task["hand"], task["object"]
    if ("hand", hand) not in cache:  # sampled by another worker: this one builds the hand's assets
        sample_grasps(loaded, hand, obj, 1, 0, cache)
    scene = scene_for(hand, obj, task.get("fingerprint"))
    grasp = plan_grasp(scene, cache[("hand", hand)], task["pos"], task["R"], task["theta"])
    return execute_and_judge(scene, grasp, task["params"])
