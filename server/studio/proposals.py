"""Model proposals: the active (or a named) synthesis model proposes grasps, MuJoCo judges them, people review them.

:func:`propose` checks everything before any work (the count, the hand and object, the model and that it was
trained for this hand and its joints, torch, that this seed was not proposed already), then samples ``n`` grasps
(:func:`server.learn.sample.sample_grasps`), executes and judges each exactly as ``ufg learn sample --validate`` and
``ufg learn eval`` do (:func:`server.learn.sample.validate`: close and squeeze, force closure + epsilon, penetration,
the functional parts touched, the lift test with the studio's criteria), ranks them (held first, then force closure,
then epsilon) and stores them in one transaction as **pending** grasps of the annotator who asked, ``source =
"model"``: reviewers accept or reject them like any grasp (``POST /api/grasps/{id}/accept``).

Provenance, in each grasp's ``meta["proposal"]``: the model's name and weights SHA-256, the seed, ``n``, the grasp's
index in the draw, its latent z, its rank and the time sampling and judging took. ``source_ref`` is
``model:<model>:<weights sha 12>:<hand>:<object>:s<seed>:n<n>:i<index>`` (unique per source): the same model, seed
and count give the same grasps, so a repeat is refused (409 ``already_proposed``) instead of stored twice; without a
seed a fresh one is drawn.

Imports neither torch nor MuJoCo until a request needs them.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import secrets
import threading
import time
from typing import Any

from server.errors import ConflictError, NotFoundError, UnavailableError, UserError
from server.learn.store import active_model, read_info

__all__ = ["MAX_PROPOSALS", "ProposalError", "check_request", "propose", "resolve_model"]

MAX_PROPOSALS = 64
"""At most this many proposals per request: each is executed and lift-tested in MuJoCo (a fraction of a second each
on a CPU core), so a larger ``n`` would hold a server thread for minutes."""

SEED_MAX = 2**31 - 1
MODELS_KEPT = 4
"""Models kept loaded (with their encoded hands and objects and MuJoCo scenes) between requests."""


class ProposalError(UserError):
    code = "proposal"


_LOCK = threading.Lock()
_MODELS: dict[tuple[str, str], tuple[Any, dict]] = {}


def torch_available() -> bool:
    """Whether torch can be imported here (without importing it)."""
    try:
        return importlib.util.find_spec("torch") is not None
    except (ImportError, ValueError):
        return False


def check_n(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_PROPOSALS:
        raise ProposalError(
            f"n is how many grasps to propose, 1..{MAX_PROPOSALS} per request (each is judged in MuJoCo), got {n!r}",
            code="bad_n",
        )
    return n


def _check_name(kind: str, name: Any) -> str:
    if not isinstance(name, str) or not name or "/" in name or "\\" in name or name.startswith("."):
        raise NotFoundError(f"no {kind} named {name!r}")
    return name


def resolve_model(name: str | None) -> dict:
    """``model.json`` of the named model (404 when there is none) or of the active one (409 ``no_model`` /
    ``no_active_model``)."""

    if name is None:
        name = active_model(required=True)
    return read_info(_check_name("model", name))


def _loaded(info: dict) -> tuple[Any, dict]:
    """The model (weights checked) and its sampling cache, kept per name and weights."""
    import torch

    from server.learn.train import load_model

    key = (info["name"], info["weights_sha256"])
    if key not in _MODELS:
        # sampling here (inline: no lift workers) runs beside the live streams: one math thread at most, so torch's
        # thread pool does not take the cores their pipelines need
        torch.set_num_threads(1)
        for old in [k for k in _MODELS if k[0] == key[0]]:
            del _MODELS[old]  # retrained under the same name
        while len(_MODELS) >= MODELS_KEPT:
            del _MODELS[next(iter(_MODELS))]  # the longest kept
        _MODELS[key] = (load_model(info["name"]), {})
    return _MODELS[key]


def source_prefix(info: dict, hand: str, obj: str, seed: int, n: int) -> str:
    return f"model:{info['name']}:{info['weights_sha256'][:12]}:{hand}:{obj}:s{seed}:n{n}:i"


def check_request(hand: str, obj: str, n: Any, model: str | None = None, seed: Any = None) -> tuple[dict, int]:
    """Every check :func:`propose` makes before any work (the count, hand, object, torch, the model and its hands,
    the seed): the model's ``model.json`` and the seed (drawn when None). Raises the request's error."""
    from server.objects import load_object
    from server.robots import load_hand

    n = check_n(n)
    desc = load_hand(_check_name("hand", hand))
    load_object(_check_name("object", obj))
    if not torch_available():
        raise UnavailableError(
            "model proposals need torch, which is not installed on this server: pip install 'ufg-studio[learn]' "
            "(make run installs it); the rest of the studio runs without it",
            code="torch_missing",
        )
    info = resolve_model(model)
    trained = info.get("hands") or {}
    if hand not in trained:
        raise ConflictError(
            f"model {info['name']!r} was trained for {', '.join(sorted(trained)) or 'no hand'}, not {hand!r}: "
            f"name another model (GET /api/models lists them) or train one on {hand}'s grasps",
            code="model_hand",
        )
    if list(trained[hand].get("joint_names") or []) != list(desc.joint_names):
        raise ConflictError(
            f"model {info['name']!r} was trained on another version of {hand}'s joints "
            f"({len(trained[hand].get('joint_names') or [])} joints, the hand has {len(desc.joint_names)} now): "
            "train it again on a fresh export",
            code="model_hand",
        )
    if seed is None:
        seed = secrets.randbelow(SEED_MAX + 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= SEED_MAX:
        raise ProposalError(f"seed must be an integer in 0..{SEED_MAX}, got {seed!r}", code="bad_seed")
    return info, seed


def _already(info: dict, hand: str, obj: str, seed: int, n: int) -> ConflictError:
    return ConflictError(
        f"model {info['name']!r} already proposed these grasps ({n} of {hand} on {obj}, seed {seed}): they are "
        "stored (GET /api/grasps); leave the seed out (a fresh one is drawn) or pick another",
        code="already_proposed",
    )


def check_new(engine: Any, info: dict, hand: str, obj: str, seed: int, n: int) -> None:
    """409 ``already_proposed`` when this model, hand, object, seed and ``n`` are stored already (the same
    grasps)."""
    import sqlalchemy as sa

    from annotation_db.engine import session_scope
    from annotation_db.models import Grasp

    prefix = source_prefix(info, hand, obj, seed, n)
    with session_scope(engine, readonly=True) as s:
        done = s.scalar(
            sa.select(sa.func.count()).select_from(Grasp).where(
                Grasp.source == "model", Grasp.source_ref.startswith(prefix, autoescape=True))
        )  # fmt: skip
    if done:
        raise _already(info, hand, obj, seed, n)


def check_unchanged(info: dict, asked: str | None) -> None:
    """409 ``model_changed`` when the model the proposals came from was retrained (its stored weights are not the
    ones sampled) or, when the request asked for the active model (``asked`` None), another one was activated
    while they were judged: nothing is stored (each grasp's provenance would name weights that are gone, or the
    model an admin has just replaced); asked again, the proposals come from the model now stored or active."""

    name = info["name"]
    try:
        now = resolve_model(name)
    except UserError:
        now = {}
    if now.get("weights_sha256") != info["weights_sha256"]:
        raise ConflictError(f"model {name!r} was retrained or removed while its proposals were judged: nothing was "
                            "stored; ask again", code="model_changed")  # fmt: skip
    if asked is None and active_model() != name:
        raise ConflictError(f"model {active_model()!r} was activated while {name!r}'s proposals were judged: "
                            "nothing was stored; ask again (the active model proposes)", code="model_changed")  # fmt: skip


def propose(
    engine: Any,
    hand: str,
    obj: str,
    n: int,
    *,
    model: str | None = None,
    seed: int | None = None,
    annotator_id: int | None = None,
    lift_params: Any = None,
    file_store: Any = None,
    progress: Any = None,
    lifts: Any = None,
    on_item: Any = None,
    checked: tuple[dict, int] | None = None,
) -> dict[str, Any]:
    """Propose, judge, rank and store ``n`` grasps of ``hand`` on ``obj`` (module docstring). Returns ``{model,
    weights_sha256, seed, hand, object, n, held, sample_s, judge_s, items}``; ``items`` ranked, each with the stored
    ``grasp_id`` and its verdict. ``progress(judged, n)``: called after each proposal is judged (the viewer's
    progress line). ``lifts``: a ``server.studio.lifts.LiftRunner`` with workers judges the proposals in its worker
    processes, off the serving process (the same verdicts), and samples them there too (torch); None or one with no
    workers: here, inline. ``on_item(item, verdict)``: each proposal as soon as it is judged (unranked, not stored
    yet: the reply's item without ``rank`` and ``grasp_id``; ``verdict.record`` its judged record), so a page shows
    the first long before the last. ``checked``: what :func:`check_request` returned for this request, when the
    caller checked it already (the route, to answer its errors at once): not checked twice."""
    import sqlalchemy as sa

    from annotation_db.engine import session_scope

    info, seed = checked if checked is not None else check_request(hand, obj, n, model, seed)
    prefix = source_prefix(info, hand, obj, seed, n)
    from annotation_db import queries
    from annotation_db.models import User
    from server.studio.core import ensure_hand, ensure_object

    # one proposal run at a time in this process: the model's caches and the MuJoCo scenes are shared, and the
    # repeat check and the write see each other (another process's repeat fails on the unique source_ref)
    with _LOCK:
        check_new(engine, info, hand, obj, seed, n)
        items, records, sample_s, judge_s = _judge(info, hand, obj, n, seed, prefix, lift_params, progress, lifts,
                                                   on_item)
        check_unchanged(info, model)
        try:
            with session_scope(engine) as s:
                ensure_hand(s, hand, file_store)
                ensure_object(s, obj, file_store)
                user = s.get(User, annotator_id) if annotator_id is not None else None
                # one INSERT ... RETURNING for the run (a fifth of n add_grasp's CPU here, beside the live streams)
                for item, grasp_id in zip(items, queries.insert_grasps(s, records, annotator=user), strict=True):
                    item["grasp_id"] = grasp_id
        except sa.exc.IntegrityError:
            raise _already(info, hand, obj, seed, n) from None
    return {
        "model": info["name"],
        "weights_sha256": info["weights_sha256"],
        "seed": seed,
        "hand": hand,
        "object": obj,
        "n": n,
        "held": sum(bool(i["lift_passed"]) for i in items),
        "sample_s": round(sample_s, 4),
        "judge_s": round(judge_s, 3),
        "items": items,
    }


def proposal_tasks(hand: str, obj: str, scene: Any, grasps: list, lift_params: Any,
                   fingerprint: str | None = None) -> list[dict]:  # fmt: skip
    """The lift workers' tasks (``server.sim.lift_jobs.judge_proposal``) of grasps planned in ``scene``
    (``grasp_scene(hand, obj)``)."""
    from server.sim.lift_jobs import fingerprint as model_fingerprint

    fp = fingerprint or model_fingerprint(scene.model)
    fields = ("hand", "object", "kind", "palm_R", "palm_T", "approach_T", "u_open", "u_close", "start_q")
    return [{"hand": hand, "object": obj, "fingerprint": fp, "params": lift_params,
             "grasp": {k: getattr(g, k) for k in fields}} for g in grasps]  # fmt: skip


def _judged_each(info, hand, obj, n, seed, lift_params, lifts, timing):
    """``(index, verdict)`` of each proposal as it is judged, and ``timing`` filled (``sample_s``, ``latent``,
    ``pos``, ``theta``). In the lift workers (``lifts`` with workers): one task samples all ``n`` (one CVAE call)
    (torch), then one task per proposal plans and judges it; inline: here, each planned just before it is judged."""
    if lifts is not None and not lifts.inline:
        model = {"model": info["name"], "weights_sha256": info["weights_sha256"]}
        plan = lifts.sample_proposals({**model, "hand": hand, "object": obj, "n": n, "seed": seed})
        timing.update(sample_s=plan["sample_s"], latent=plan["latent"], pos=plan["pos"], theta=plan["theta"])
        tasks = [{**model, "hand": hand, "object": obj, "fingerprint": plan["fingerprint"], "params": lift_params,
                  "pos": plan["pos"][i], "R": plan["R"][i], "theta": plan["theta"][i]} for i in range(n)]  # fmt: skip
        yield from lifts.judge_proposals_each(tasks, planned=False)
        return
    from server.learn.sample import grasp_scene, plan_grasp, sample_grasps
    from server.sim.verdict import execute_and_judge

    loaded, cache = _loaded(info)
    prop = sample_grasps(loaded, hand, obj, n, seed, cache)
    timing.update(sample_s=prop.time_s, latent=prop.latent, pos=prop.pos, theta=prop.theta)
    scene = grasp_scene(hand, obj, cache)
    ha = cache[("hand", hand)]
    for i in range(n):
        yield i, execute_and_judge(scene, plan_grasp(scene, ha, prop.pos[i], prop.R[i], prop.theta[i]), lift_params)


def _item(i: int, v: Any, timing: dict) -> dict[str, Any]:
    """One judged proposal's view (unranked, not stored yet): its verdict, the judged pose, what the model said."""
    return {
        "index": i,
        "latent": [float(x) for x in timing["latent"][i]],
        **v.to_dict(),
        "base_pos": [float(x) for x in v.record.base_pos],
        "base_quat_wxyz": [float(x) for x in v.record.base_quat_wxyz],
        "joint_names": list(v.record.joint_names),
        "joint_values": [float(x) for x in v.record.joint_values],
        "proposed": {
            "base_pos": [float(x) for x in timing["pos"][i]],
            "joint_values": [float(x) for x in timing["theta"][i]],
        },
    }


def _judge(info, hand, obj, n, seed, prefix, lift_params, progress=None, lifts=None, on_item=None):
    t0 = time.perf_counter()
    timing: dict[str, Any] = {}
    judged = []
    for i, v in _judged_each(info, hand, obj, n, seed, lift_params, lifts, timing):
        judged.append((i, v))
        if on_item is not None:
            on_item(_item(i, v, timing), v)
        if progress is not None:
            progress(len(judged), n)
    judge_s = time.perf_counter() - t0 - timing["sample_s"]
    judged.sort(key=lambda iv: (not iv[1].lift_passed, not iv[1].force_closure, -iv[1].epsilon, iv[0]))
    items, records = [], []
    for rank, (i, v) in enumerate(judged):
        item = _item(i, v, timing)
        meta = dict(v.record.meta)
        meta["proposal"] = {
            "model": info["name"],
            "weights_sha256": info["weights_sha256"],
            "seed": seed,
            "n": n,
            "index": i,
            "latent": item["latent"],
            "rank": rank,
            "sample_s": round(timing["sample_s"], 4),
            "judge_s": round(judge_s / n, 4),
        }
        records.append(
            dataclasses.replace(
                v.record,
                source="model",
                source_ref=f"{prefix}{i}",
                status="pending",
                annotator=None,
                meta=meta,
            )
        )
        items.append({"rank": rank, **item})
    return items, records, timing["sample_s"], judge_s
