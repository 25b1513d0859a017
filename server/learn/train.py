"""Training the CVAE on exports: assets (clouds, FK) per hand and object, the paper's losses, the loop with
checkpoints (resumable), and the stored model (``<data dir>/models/<name>/``, weights in the file store).

A stored model folder holds ``model.json`` (config, hands with their joint names and limits, the exports' manifest
SHA-256s, the code version, metrics, the weights' SHA-256 in the file store), ``checkpoint.pt`` (the latest
training state: resume from it), ``history.jsonl`` (losses per step) and ``loss.png``.
"""

from __future__ import annotations

import io
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from annotation_db.filestore import FileStore
from server.core.config import get_settings
from server.learn.clouds import hand_cloud, object_cloud
from server.learn.data import GraspTable, read_export
from server.learn.fk import HandFK
from server.learn.model import CVAE, rotation_6d_to_matrix
from server.learn.store import MODEL_FILE, ModelError, check_weights, list_models, models_dir, read_info
from server.robots import compile_hand, load_hand
from server.robots.description import HandDescription, quat_to_matrix

__all__ = [
    "HandAssets",
    "ModelError",
    "ObjectAssets",
    "Trained",
    "add_posterior_bank",
    "batch_loss",
    "kl_term",
    "kl_weight",
    "list_models",
    "load_model",
    "models_dir",
    "posterior_bank",
    "read_info",
    "train",
]

CHECKPOINT = "checkpoint.pt"


# ------------------------------------------------------------------------------------------------------ assets


@dataclass
class HandAssets:
    """One hand for the model: its description, FK, the rest cloud (palm frame, centred for the encoder) and the
    keypoints the reconstruction loss poses (a subset of the cloud)."""

    name: str
    desc: HandDescription
    fk: HandFK
    body: torch.Tensor
    local: torch.Tensor
    rest: torch.Tensor
    kp_body: torch.Tensor
    kp_local: torch.Tensor
    kp_index: torch.Tensor
    limits: torch.Tensor

    @classmethod
    def build(cls, name: str, n_points: int, n_keypoints: int, seed: int = 0) -> HandAssets:
        desc = load_hand(name)
        model = compile_hand(desc)
        fk = HandFK(
            model, desc.joint_names, desc.palm.body, desc.palm.pos, desc.palm.quat_wxyz, torch.float32
        )
        cloud = hand_cloud(model, desc.palm.body, desc.palm.pos, desc.palm.quat_wxyz, n_points, seed)
        rest = torch.tensor(cloud.rest, dtype=torch.float32)
        kp = np.random.default_rng(seed + 1).choice(n_points, size=min(n_keypoints, n_points), replace=False)
        return cls(
            name,
            desc,
            fk,
            torch.tensor(cloud.body),
            torch.tensor(cloud.local, dtype=torch.float32),
            rest - rest.mean(dim=0),
            torch.tensor(cloud.body[kp]),
            torch.tensor(cloud.local[kp], dtype=torch.float32),
            torch.tensor(kp),
            torch.tensor(np.asarray(desc.limits, float), dtype=torch.float32),
        )

    def pose(self, R, T, theta, keypoints: bool = True) -> torch.Tensor:
        body, local = (self.kp_body, self.kp_local) if keypoints else (self.body, self.local)
        return self.fk.transform_points(R, T, theta, body, local).float()


@dataclass
class ObjectAssets:
    """One object: a cloud of ``2 n`` surface points (object frame; each batch draws ``n`` of them), its category
    and the size of its bounding box (for the nearest-neighbour baseline)."""

    name: str
    category: str
    points: np.ndarray
    extent: np.ndarray

    @classmethod
    def build(cls, name: str, n_points: int, seed: int = 0) -> ObjectAssets:
        from server.objects import load_object

        odesc = load_object(name)
        pts = object_cloud(odesc, 2 * n_points, seed)
        return cls(name, str(odesc.category), pts, pts.max(axis=0) - pts.min(axis=0))


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def object_input(obj: ObjectAssets, n: int, rng: np.random.Generator, angle: float = 0.0):
    """``(points (1, n, 3) centred, centroid (3,), Rz (3,3))``: n of the object's points turned by ``angle`` about
    the object's z axis (the vertical: gravity stays where it was), centred on their centroid."""
    idx = rng.choice(len(obj.points), size=n, replace=False)
    Rz = _rot_z(angle)
    pts = obj.points[idx] @ Rz.T
    c = pts.mean(axis=0)
    return torch.tensor(pts - c, dtype=torch.float32)[None], c, Rz


# ------------------------------------------------------------------------------------------------------ losses


def kl_weight(cfg: dict, step: int) -> float:
    """The CVAE's KL weight at training step ``step`` (0-based): ``w_kl``, ramped linearly from 0 over the first
    ``kl_warmup`` steps when the config has them (a KL warm-up: the posterior learns to carry the grasp before the
    KL term pulls it onto the prior N(0, I) that sampling draws from)."""
    w, n = float(cfg["w_kl"]), int(cfg.get("kl_warmup", 0) or 0)
    return w if n <= 0 else w * min(1.0, step / n)


def kl_term(
    mu: torch.Tensor, logvar: torch.Tensor, free_bits: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(the KL loss term, the KL itself)``, both the batch mean of KL(q(z | grasp) || N(0, I)) summed over the
    latent dimensions; with ``free_bits`` > 0 each dimension's batch-mean KL counts at least that much (nats) in
    the loss term, so the optimiser gains nothing by collapsing a dimension below it."""
    per_dim = (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).mean(dim=0)
    kl = per_dim.sum()
    return (per_dim.clamp(min=float(free_bits)).sum() if free_bits > 0 else kl), kl


def _posterior(model: CVAE, hand: HandAssets, fh, fo, obj_pts, kp_true):
    # the posterior sees the hand's keypoints at the true grasp and as many object points (the first ones of the
    # already shuffled draw), with their features
    q = min(obj_pts.shape[1], 2 * kp_true.shape[1])
    return model.posterior_z(fh[:, hand.kp_index], fo[:, :q], kp_true, obj_pts[:, :q])


def posterior_bank(
    model: CVAE, cfg: dict, tables: list[GraspTable], hands: dict, objects: dict, categories: dict[str, str]
) -> dict:
    """The aggregate posterior of the training grasps, for sampling (``prior: "aggregate"``,
    :func:`server.learn.sample.sample_grasps`): every train-split grasp's ``q(z | grasp)`` mean and standard
    deviation, with its hand and its object's category (``{"mu", "std", "hand", "category"}``). Drawing z from
    it instead of N(0, I) closes the gap between the posterior the decoder was trained on and the prior (a
    density fitted to the latents after training: the posteriors' mixture, per category)."""
    mus, stds, hand_of, cat_of = [], [], [], []
    was = model.training
    model.eval()
    with torch.no_grad():
        for ti, oname, ix in _groups(tables, "train"):
            tab = tables[ti]
            hand = hands[tab.hand]
            obj_pts, c, Rz = object_input(objects[oname], int(cfg["n_obj"]), np.random.default_rng(0), 0.0)
            R = torch.tensor(Rz @ quat_to_matrix(tab.quat[ix]), dtype=torch.float32)
            T = torch.tensor(tab.pos[ix] @ Rz.T - c, dtype=torch.float32)
            fh, fo = model.encode(hand.rest[None], obj_pts)
            mu, logvar = _posterior(
                model,
                hand,
                fh,
                fo,
                obj_pts,
                hand.pose(R, T, torch.tensor(tab.theta[ix], dtype=torch.float32)),
            )
            mus.append(mu)
            stds.append(torch.exp(0.5 * logvar))
            hand_of += [tab.hand] * len(ix)
            cat_of += [categories.get(oname, "")] * len(ix)
    model.train(was)
    return {"mu": torch.cat(mus), "std": torch.cat(stds), "hand": hand_of, "category": cat_of}


def batch_loss(
    model: CVAE,
    cfg: dict,
    hand: HandAssets,
    obj_pts,
    c,
    Rz,
    pos,
    quat,
    theta,
    gen: torch.Generator,
    w_kl: float | None = None,
):
    """The paper's loss on one batch of one hand on one object (grasps ``pos`` (B,3), ``quat`` (B,4), ``theta``
    (B,n), object frame): KL + grasp-vector L1 + keypoint L1 through the FK. ``w_kl``: the KL weight of this step
    (:func:`kl_weight`; default the config's ``w_kl``). Returns ``(total, parts dict)``."""
    R = torch.tensor(Rz @ quat_to_matrix(quat), dtype=torch.float32)
    T = torch.tensor(pos @ Rz.T - c, dtype=torch.float32)
    th = torch.tensor(theta, dtype=torch.float32)
    fh, fo = model.encode(hand.rest[None], obj_pts)
    kp_true = hand.pose(R, T, th)
    mu, logvar = _posterior(model, hand, fh, fo, obj_pts, kp_true)
    eps = torch.randn(mu.shape, generator=gen)
    z = mu + eps * torch.exp(0.5 * logvar)
    t, r6, th_hat = model.decode(hand.name, fh, fo, z)
    r6_true = torch.cat([R[:, :, 0], R[:, :, 1]], dim=-1)
    l_t = (t - T).abs().mean()
    l_r = (r6 - r6_true).abs().mean()
    l_j = (th_hat - th).abs().mean()
    R_hat = rotation_6d_to_matrix(r6)
    kp_hat = hand.pose(R_hat, t, th_hat)
    l_kp = (kp_hat - kp_true).abs().mean()
    kl_loss, kl = kl_term(mu, logvar, float(cfg.get("free_bits", 0.0) or 0.0))
    total = (
        cfg["w_trans"] * l_t
        + cfg["w_rot"] * l_r
        + cfg["w_joint"] * l_j
        + cfg["w_keypoint"] * l_kp
        + (float(cfg["w_kl"]) if w_kl is None else w_kl) * kl_loss
    )
    parts = {
        k: float(v.detach())
        for k, v in (
            ("loss", total),
            ("trans_m", l_t),
            ("rot", l_r),
            ("joint_rad", l_j),
            ("keypoint_m", l_kp),
            ("kl", kl),
        )
    }
    return total, parts


# ------------------------------------------------------------------------------------------------------ training


@dataclass
class Trained:
    name: str
    folder: Path
    info: dict


def _groups(tables: list[GraspTable], split: str) -> list[tuple[int, str, np.ndarray]]:
    out = []
    for ti, tab in enumerate(tables):
        keep = tab.splits == split
        for obj in sorted(set(tab.objects[keep].tolist())):
            out.append((ti, obj, np.flatnonzero(keep & (tab.objects == obj))))
    return out


def _atomic_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, path)


def _save_checkpoint(folder: Path, state: dict) -> None:
    buf = io.BytesIO()
    torch.save(state, buf)
    _atomic_bytes(folder / CHECKPOINT, buf.getvalue())


def read_checkpoint(path: Path) -> dict:
    """A checkpoint file, or a :class:`ModelError` (``code="checkpoint"``) saying it is corrupt."""
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise ModelError(f"no checkpoint at {path}", code="checkpoint") from None
    except Exception as exc:  # noqa: BLE001 (torch raises many kinds on a truncated or foreign file)
        raise ModelError(
            f"{path}: not a readable model checkpoint ({type(exc).__name__}: {str(exc)[:120]}); "
            "train it again (ufg learn train ... --out NAME)",
            code="checkpoint",
        ) from None
    if not isinstance(state, dict) or "model" not in state or "cfg" not in state:
        raise ModelError(
            f"{path}: not a ufg model checkpoint (no model weights and config in it)", code="checkpoint"
        )
    return state


def train(
    tables: list[GraspTable],
    cfg: dict,
    name: str,
    progress: bool = True,
    max_steps: int | None = None,
    checkpoint_every: int = 50,
    max_seconds: float | None = None,
) -> Trained:
    """Train (or resume: a ``checkpoint.pt`` of the same config and data in the model's folder) and store.

    ``max_steps`` (all steps, resumed ones included) overrides the config's epochs; ``max_seconds`` stops this run
    after that much wall time (a budget; the checkpoint keeps the rest resumable)."""

    folder = models_dir() / name
    folder.mkdir(parents=True, exist_ok=True)
    seed = int(cfg.get("seed", 0))
    torch.manual_seed(seed)
    hands = {t.hand: HandAssets.build(t.hand, cfg["n_hand"], cfg["n_keypoints"], seed) for t in tables}
    groups = _groups(tables, "train")
    if not groups:
        raise ModelError("the exports hold no train-split grasps", code="no_train")
    objects = {o: ObjectAssets.build(o, cfg["n_obj"], seed) for o in sorted({g[1] for g in groups})}
    categories = sorted(
        {t.object_categories.get(o, "") or str(t.categories[0]) for t in tables for o in t.objects}
    )
    model = CVAE(cfg, {h: a.limits for h, a in hands.items()}, categories)
    opt = torch.optim.Adam(model.parameters(), lr=float(cfg["lr"]))
    data_key = sorted(t.manifest_sha256 for t in tables)
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    step, history, epoch0 = 0, [], 0
    ck = folder / CHECKPOINT
    if ck.is_file():
        state = read_checkpoint(ck)
        same = state.get("data") == data_key and {k: v for k, v in state["cfg"].items() if k != "epochs"} == {
            k: v for k, v in cfg.items() if k != "epochs"
        }
        if not same:
            raise ModelError(
                f"{folder}: a checkpoint of another config or data is there; pick another --out "
                f"name or `ufg learn remove {name}`",
                code="checkpoint_mismatch",
            )
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step, history, epoch0 = int(state["step"]), list(state["history"]), int(state["epoch"])
        rng.bit_generator.state = state["rng"]
        gen.set_state(state["gen"])
    epochs = int(cfg["epochs"])
    per_epoch = sum(math.ceil(len(ix) / int(cfg["batch"])) for _, _, ix in groups)
    total = epochs * per_epoch if max_steps is None else int(max_steps)  # --max-steps overrides the epochs
    bar = None
    if progress:
        bar = tqdm(
            total=total, initial=step, unit="step", file=sys.stderr, desc=f"train {name}", mininterval=0.5
        )
    t0 = time.perf_counter()
    model.train()
    epoch = epoch0
    done = step >= total
    while not done and (epoch < epochs or max_steps is not None):
        order = rng.permutation(len(groups))
        for gi in order:
            ti, oname, ix = groups[gi]
            tab = tables[ti]
            ix = rng.permutation(ix)
            for b0 in range(0, len(ix), int(cfg["batch"])):
                bi = ix[b0 : b0 + int(cfg["batch"])]
                angle = float(rng.uniform(0, 2 * math.pi)) if cfg.get("augment_z", True) else 0.0
                obj_pts, c, Rz = object_input(objects[oname], int(cfg["n_obj"]), rng, angle)
                loss, parts = batch_loss(
                    model,
                    cfg,
                    hands[tab.hand],
                    obj_pts,
                    c,
                    Rz,
                    tab.pos[bi],
                    tab.quat[bi],
                    tab.theta[bi],
                    gen,
                    w_kl=kl_weight(cfg, step),
                )
                opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
                opt.step()
                step += 1
                history.append({"step": step, "epoch": epoch, "hand": tab.hand, "object": oname, **parts})
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(
                        loss=f"{parts['loss']:.3f}",
                        t=f"{parts['trans_m'] * 100:.1f}cm",
                        j=f"{parts['joint_rad']:.3f}",
                        kl=f"{parts['kl']:.2f}",
                    )
                if step % checkpoint_every == 0:
                    _save_checkpoint(
                        folder, _state(model, opt, cfg, data_key, step, epoch, history, rng, gen)
                    )
                if step >= total or (max_seconds is not None and time.perf_counter() - t0 > max_seconds):
                    done = True
                    break
            if done:
                break
        else:
            epoch += 1
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    _save_checkpoint(folder, _state(model, opt, cfg, data_key, step, epoch, history, rng, gen))
    obj_cats = {o: c for t in tables for o, c in t.object_categories.items()}
    model.z_bank = posterior_bank(model, cfg, tables, hands, objects, obj_cats)
    info = _store(folder, name, model, cfg, tables, hands, history, wall, step, get_settings().file_store)
    return Trained(name, folder, info)


def _state(model, opt, cfg, data_key, step, epoch, history, rng, gen) -> dict:
    return {
        "model": model.state_dict(),
        "opt": opt.state_dict(),
        "cfg": dict(cfg),
        "data": data_key,
        "step": step,
        "epoch": epoch,
        "history": history,
        "rng": rng.bit_generator.state,
        "gen": gen.get_state(),
        "hands": list(model.hands),
        "categories": model.categories,
    }


def _store(folder, name, model, cfg, tables, hands, history, wall, steps, file_store) -> dict:
    from annotation_db.export.manifest import code_version

    buf = io.BytesIO()
    torch.save(
        {
            "model": model.state_dict(),
            "cfg": dict(cfg),
            "hands": list(model.hands),
            "categories": model.categories,
            "z_bank": model.z_bank,
        },
        buf,
    )
    sha = FileStore(file_store).put_bytes(buf.getvalue())
    last = history[-min(len(history), 20) :]
    metrics = (
        {
            k: float(np.mean([h[k] for h in last]))
            for k in ("loss", "trans_m", "rot", "joint_rad", "keypoint_m", "kl")
        }
        if last
        else {}
    )
    first = history[: min(len(history), 20)]
    if first:
        metrics["first_loss"] = float(np.mean([h["loss"] for h in first]))
    info = {
        "name": name,
        "config": dict(cfg),
        "params": int(sum(p.numel() for p in model.parameters())),
        "hands": {
            h: {
                "joint_names": list(a.desc.joint_names),
                "limits": a.limits.tolist(),
                "version": int(getattr(a.desc, "version", 1)),
            }
            for h, a in hands.items()
        },
        "categories": model.categories,
        "data": [
            {
                "hand": t.hand,
                "source": t.source,
                "manifest_sha256": t.manifest_sha256,
                "train_grasps": int((t.splits == "train").sum()),
                "test_grasps": int((t.splits == "test").sum()),
                "splits": {o: s for o, s in sorted(t.object_splits.items())},
                "categories": {o: c for o, c in sorted(t.object_categories.items())},
            }
            for t in tables
        ],
        "code_version": code_version(),
        "torch": torch.__version__,
        "weights_sha256": sha,
        "steps": steps,
        "train_time_s": round(wall, 2),
        "metrics": metrics,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (folder / "history.jsonl").write_text("".join(json.dumps(h) + "\n" for h in history), encoding="utf-8")
    _atomic_bytes(folder / MODEL_FILE, json.dumps(info, indent=1).encode())
    _plot(folder / "loss.png", history, name)
    return info


def _plot(path: Path, history: list[dict], name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    steps = [h["step"] for h in history]
    axes[0].plot(steps, [h["loss"] for h in history], lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_title(f"{name}: total loss")
    for k, lab in (
        ("trans_m", "translation L1 (m)"),
        ("keypoint_m", "keypoint L1 (m)"),
        ("joint_rad", "joints L1"),
    ):
        axes[1].plot(steps, [h[k] for h in history], lw=0.8, label=lab)
    axes[1].set_yscale("log")
    axes[1].legend(fontsize=7)
    for a in axes:
        a.set_xlabel("step")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


# ------------------------------------------------------------------------------------------------------ loading


@dataclass
class LoadedModel:
    name: str
    info: dict
    model: CVAE


def load_model(name: str) -> LoadedModel:
    """A stored model, weights read from the file store and checked against ``model.json``'s SHA-256."""
    info = read_info(name)
    state = read_checkpoint(check_weights(info))
    limits = {h: torch.tensor(v["limits"], dtype=torch.float32) for h, v in info["hands"].items()}
    model = CVAE(state["cfg"], limits, state.get("categories"))
    model.load_state_dict(state["model"])
    model.z_bank = state.get("z_bank")  # models stored before it have none: they sample N(0, I) only
    model.eval()
    return LoadedModel(name, info, model)


def add_posterior_bank(name: str) -> dict:
    """Give a model stored before :func:`posterior_bank` existed its training grasps' posteriors (computed from its
    exports, ``model.json``'s data sources), so it samples with the ``aggregate`` prior: the weights file is stored
    again with them (a new SHA-256 in ``model.json``; activate it again if it was the active model). Returns the
    new ``model.json`` content."""

    loaded = load_model(name)
    model, info = loaded.model, loaded.info
    cfg = model.cfg
    seed = int(cfg.get("seed", 0))
    tables = [
        read_export(d["source"], expect_joint_names=info["hands"][d["hand"]]["joint_names"])
        for d in info["data"]
    ]
    hands = {t.hand: HandAssets.build(t.hand, cfg["n_hand"], cfg["n_keypoints"], seed) for t in tables}
    names = sorted({g[1] for g in _groups(tables, "train")})
    objects = {o: ObjectAssets.build(o, cfg["n_obj"], seed) for o in names}
    obj_cats = {o: c for t in tables for o, c in t.object_categories.items()}
    bank = posterior_bank(model, cfg, tables, hands, objects, obj_cats)
    state = read_checkpoint(check_weights(info))
    state["z_bank"] = bank
    buf = io.BytesIO()
    torch.save(state, buf)
    info["weights_sha256"] = FileStore(get_settings().file_store).put_bytes(buf.getvalue())
    info["posterior_bank"] = len(bank["mu"])
    _atomic_bytes(models_dir() / name / MODEL_FILE, json.dumps(info, indent=1).encode())
    return info
