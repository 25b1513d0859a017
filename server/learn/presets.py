"""Model and training presets, as data (``ufg learn train --preset NAME``).

``tiny``: the tests' (seconds on a CPU). ``cpu``: about 1 M parameters, 1024 object / 512 hand points, sized so the
seed set trains on a 2-core machine. ``paper``: the paper's sizes (2500 / 2000 points, k = 32, embedding 128, the
code's feed-forward width 512, Adam 1e-5, 15 epochs), for a GPU. Loss weights are the paper code's: KL 0.01, the grasp
vector's L1 with translation 100, rotation 1.5, joints 10, and the keypoint L1 through the torch FK. ``augment_z``
turns each batch's object and grasps by a random angle about the vertical (``cpu`` leaves it off: on a few minutes of
CPU the model learns the objects' canonical frames first; the functional parts of a category sit alike in them).
``posterior_pos_scale``: the CVAE posterior's point coordinates times this (:class:`server.learn.model.Posterior`;
models stored without it read 1). An optional ``z_scale`` (default 1) scales the prior's draws when sampling: 0 decodes
the prior's mean (``bench/learn.py --diagnose``). ``prior``: where sampling draws z from
(:func:`server.learn.sample.sample_grasps`): ``"aggregate"`` (every preset) the training grasps' posteriors of the
object's category, kept with the model (:func:`server.learn.train.posterior_bank`), or ``"normal"``, N(0, I) as the
paper's code does; on the seed set one model lifts 68.3 % with the first and 33.3 % with the second
(docs/learn.md). ``kl_warmup`` (steps; default 0) ramps the KL weight up from 0 (:func:`server.learn.train.kl_weight`),
``free_bits`` (nats per latent dimension; default 0) floors each dimension's KL in the loss.
"""

from __future__ import annotations

from server.errors import UserError

__all__ = ["PRESETS", "preset"]

_LOSS = {"w_kl": 0.01, "w_trans": 100.0, "w_rot": 1.5, "w_joint": 10.0, "w_keypoint": 100.0}

PRESETS: dict[str, dict] = {
    "tiny": {
        "n_obj": 128,
        "n_hand": 64,
        "n_keypoints": 32,
        "k": 8,
        "widths": [16, 16, 32],
        "emb": 32,
        "heads": 4,
        "ff": 64,
        "latent": 4,
        "posterior_hidden": 32,
        "posterior_pos_scale": 10.0,
        "prior": "aggregate",
        "head_hidden": 64,
        "dynamic": False,
        "batch": 16,
        "lr": 1e-3,
        "epochs": 3,
        "augment_z": True,
        "seed": 0,
        **_LOSS,
    },
    "cpu": {
        "n_obj": 1024,
        "n_hand": 512,
        "n_keypoints": 128,
        "k": 16,
        "widths": [64, 64, 128],
        "emb": 128,
        "heads": 4,
        "ff": 256,
        "latent": 4,
        "posterior_hidden": 128,
        "posterior_pos_scale": 10.0,
        "prior": "aggregate",
        "head_hidden": 256,
        "dynamic": False,
        "batch": 32,
        "lr": 1e-3,
        "epochs": 60,
        "augment_z": False,
        "seed": 0,
        **_LOSS,
    },
    "paper": {
        "n_obj": 2500,
        "n_hand": 2000,
        "n_keypoints": 512,
        "k": 32,
        "widths": [64, 64, 128, 256],
        "emb": 128,
        "heads": 4,
        "ff": 512,
        "latent": 4,
        "posterior_hidden": 256,
        "posterior_pos_scale": 10.0,
        "prior": "aggregate",
        "head_hidden": 512,
        "dynamic": True,
        "batch": 64,
        "lr": 1e-5,
        "epochs": 15,
        "augment_z": True,
        "seed": 0,
        **_LOSS,
    },
}


def preset(name: str, **overrides) -> dict:
    """A copy of preset ``name`` with ``overrides`` (None values ignored)."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r}: use {', '.join(PRESETS)}", code="preset")
    cfg = dict(PRESETS[name], preset=name)
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    return cfg
