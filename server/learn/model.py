"""The paper's CVAE for multi-hand functional grasp synthesis (a DRO-Grasp-like split), in torch.

- :class:`DGCNN`: EdgeConv layers on k nearest neighbours, one per cloud (hand at rest, object), per-point features.
- :class:`CrossBlock`: a transformer block each way, the hand's points attending to the object's and back (4 heads),
  added to the encoder features as residuals.
- :class:`Posterior`: the CVAE's q(z | grasp, object): the hand cloud posed at the true grasp (through the torch FK)
  and the object cloud, with their features, max-pooled into ``mu, logvar`` (latent size 4); training only.
- The paper's representation: max-pooled hand and object features joined with z (2 * 128 + 4 = 260 values at the
  paper's size), into one :class:`GraspHead` per hand built from its description: palm translation (object frame,
  relative to the object cloud's centroid), 6-D rotation, joint values squashed into the joint limits.

Batches share one object and one hand: the encoders and the transformer run once per batch, the posterior and the
head once per grasp. A hand the model was not built for is refused (:class:`UnknownHandError`).
"""

from __future__ import annotations

from typing import cast

import torch
from torch import nn

from server.errors import UserError

__all__ = ["CVAE", "DGCNN", "GraspHead", "UnknownHandError", "rotation_6d_to_matrix"]


class UnknownHandError(UserError):
    code = "unknown_hand"


def knn(x: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, N, k) of each point's k nearest neighbours (itself included) in feature space x (B, N, C)."""
    d = torch.cdist(x, x)
    return d.topk(min(k, x.shape[1]), dim=-1, largest=False).indices


class EdgeConv(nn.Module):
    """One EdgeConv layer, ``max_j LeakyReLU(LN(W [x_i, x_j - x_i]))`` over the k neighbours j of i, computed as
    ``(W1 - W2) x_i + W2 x_j`` per point before gathering (the same linear map, 2k times cheaper); the norm and the
    activation follow the max over the neighbours."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.lin = nn.Linear(2 * c_in, c_out)
        self.norm = nn.LayerNorm(c_out)
        self.c_in = c_in

    def forward(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        W1, W2 = self.lin.weight[:, : self.c_in], self.lin.weight[:, self.c_in :]
        a = x @ (W1 - W2).T + self.lin.bias
        b = x @ W2.T
        B = x.shape[0]
        nb = b[torch.arange(B, device=x.device)[:, None, None], idx]  # (B, N, k, w)
        return nn.functional.leaky_relu(self.norm(a + nb.max(dim=2).values), 0.2)


class DGCNN(nn.Module):
    """EdgeConv stack: (B, N, 3) -> (B, N, emb). ``dynamic``: neighbours recomputed in each layer's feature space
    (DGCNN proper); otherwise the 3-D neighbours are reused (cheaper on a CPU)."""

    def __init__(self, widths: list[int], emb: int, k: int, dynamic: bool = True) -> None:
        super().__init__()
        self.k, self.dynamic = k, dynamic
        layers, c = [], 3
        for w in widths:
            layers.append(EdgeConv(c, w))
            c = w
        self.layers = nn.ModuleList(layers)
        self.out = nn.Sequential(nn.Linear(sum(widths), emb), nn.LayerNorm(emb), nn.LeakyReLU(0.2))

    def forward(self, pts: torch.Tensor) -> torch.Tensor:
        idx = knn(pts, self.k)
        h, feats = pts, []
        for i, layer in enumerate(self.layers):
            if self.dynamic and i > 0:
                idx = knn(h, self.k)
            h = layer(h, idx)
            feats.append(h)
        return self.out(torch.cat(feats, dim=-1))


class CrossBlock(nn.Module):
    """One transformer block: ``src`` attends to ``tgt`` (4 heads), then a feed-forward layer; returns the update."""

    def __init__(self, emb: int, heads: int, ff: int) -> None:
        super().__init__()
        self.attn = nn.MultiheadAttention(emb, heads, batch_first=True)
        self.n1, self.n2 = nn.LayerNorm(emb), nn.LayerNorm(emb)
        self.ff = nn.Sequential(nn.Linear(emb, ff), nn.GELU(), nn.Linear(ff, emb))

    def forward(self, src: torch.Tensor, tgt: torch.Tensor) -> torch.Tensor:
        a, _ = self.attn(src, tgt, tgt, need_weights=False)
        h = self.n1(src + a)
        return self.n2(h + self.ff(h)) - src


class Posterior(nn.Module):
    """q(z | posed hand cloud, object cloud, their features): shared MLP + max pool -> (mu, logvar).

    ``pos_scale`` multiplies the points' coordinates (metres) before the MLP, so the few-centimetre differences
    between grasps are not small beside the 128 feature values next to them (the features of the hand at rest, the
    same for every grasp of a batch). Measured (tests/test_learn_model.py, docs/learn.md): 100 steps on one object's
    grasps give KL 6.7 and 1.8 cm translation error at scale 10, KL 0.2 and 2.8 cm at scale 1 (posterior collapse:
    z carries no grasp and the decoder learns the object's mean grasp). On the seed set's ``cpu`` run z still wakes
    up only after 550-600 steps."""

    def __init__(self, emb: int, hidden: int, latent: int, pos_scale: float = 1.0) -> None:
        super().__init__()
        self.pos_scale = float(pos_scale)
        self.point = nn.Sequential(nn.Linear(3 + emb, hidden), nn.LeakyReLU(0.2), nn.Linear(hidden, hidden))
        self.head = nn.Sequential(
            nn.Linear(hidden, 4 * latent), nn.LeakyReLU(0.2), nn.Linear(4 * latent, 2 * latent)
        )

    def forward(self, pts: torch.Tensor, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.point(torch.cat([pts * self.pos_scale, feats], dim=-1)).max(dim=1).values
        mu, logvar = self.head(h).chunk(2, dim=-1)
        return mu, logvar.clamp(-10, 10)


def rotation_6d_to_matrix(r6: torch.Tensor) -> torch.Tensor:
    """Zhou et al.'s 6-D rotation (the first two columns) -> (B, 3, 3) by Gram-Schmidt."""
    a, b = r6[..., :3], r6[..., 3:]
    x = nn.functional.normalize(a, dim=-1)
    y = nn.functional.normalize(b - (x * b).sum(-1, keepdim=True) * x, dim=-1)
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


class GraspHead(nn.Module):
    """One hand's output head: 260-value representation -> translation (3), 6-D rotation, joints in limits."""

    lo: torch.Tensor  # buffers (register_buffer), declared for the type checker
    hi: torch.Tensor

    def __init__(self, in_dim: int, hidden: int, limits: torch.Tensor) -> None:
        super().__init__()
        n = limits.shape[0]
        self.register_buffer("lo", limits[:, 0].clone().float())
        self.register_buffer("hi", limits[:, 1].clone().float())
        self.net = nn.Sequential(
            nn.Linear(in_dim, hidden),
            nn.LeakyReLU(0.2),
            nn.Linear(hidden, hidden),
            nn.LeakyReLU(0.2),
            nn.Linear(hidden, 9 + n),
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        out = self.net(x)
        eye6 = torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=out.dtype)
        t, r6, j = out[:, :3] * 0.1, out[:, 3:9] + eye6, out[:, 9:]
        theta = self.lo + (self.hi - self.lo) * torch.sigmoid(j)
        return t, r6, theta


class CVAE(nn.Module):
    """The whole model for a set of hands (``limits``: hand -> (n, 2) joint limits, description order).

    ``conditioning``: ``"pointcloud"`` (the paper), ``"none"`` (the object feature zeroed: the no-condition
    ablation) or ``"onehot"`` (the object's category as a one-hot vector instead of its cloud: ``categories``)."""

    def __init__(
        self, cfg: dict, limits: dict[str, torch.Tensor], categories: list[str] | None = None
    ) -> None:
        super().__init__()
        self.cfg = dict(cfg)
        emb, latent = int(cfg["emb"]), int(cfg["latent"])
        self.latent = latent
        self.conditioning = cfg.get("conditioning", "pointcloud")
        self.categories = list(categories or [])
        self.enc_hand = DGCNN(list(cfg["widths"]), emb, int(cfg["k"]), bool(cfg.get("dynamic", True)))
        self.enc_obj = DGCNN(list(cfg["widths"]), emb, int(cfg["k"]), bool(cfg.get("dynamic", True)))
        self.tf_hand = CrossBlock(emb, int(cfg["heads"]), int(cfg["ff"]))
        self.tf_obj = CrossBlock(emb, int(cfg["heads"]), int(cfg["ff"]))
        self.onehot = nn.Linear(max(1, len(self.categories)), emb)
        self.posterior = Posterior(
            emb, int(cfg["posterior_hidden"]), latent, float(cfg.get("posterior_pos_scale", 1.0))
        )
        self.heads = nn.ModuleDict(
            {h: GraspHead(2 * emb + latent, int(cfg["head_hidden"]), lim) for h, lim in limits.items()}
        )
        #: the training grasps' posteriors (:func:`server.learn.train.posterior_bank`), set after training and on
        #: loading; None for a model stored before it (sampling then draws from N(0, I) only)
        self.z_bank: dict | None = None

    @property
    def hands(self) -> list[str]:
        return list(self.heads)

    def head(self, hand: str) -> GraspHead:
        if hand not in self.heads:
            raise UnknownHandError(
                f"the model was trained for {', '.join(self.hands)}, not {hand!r}: train one "
                f"with {hand}'s export (ufg learn train --data ...)"
            )
        return cast(GraspHead, self.heads[hand])  # nn.ModuleDict of GraspHead

    def encode(self, hand_pts: torch.Tensor, obj_pts: torch.Tensor, category: str | None = None):
        """Per-point features of one hand cloud (1, Nh, 3; centred) and one object cloud (1, No, 3; centred)
        after the cross-attention: ``(hand_feat (1, Nh, E), obj_feat (1, No, E))``."""
        fh = self.enc_hand(hand_pts)
        fo = self.enc_obj(obj_pts)
        if self.conditioning == "none":
            fo = torch.zeros_like(fo)
        elif self.conditioning == "onehot":
            v = torch.zeros(1, max(1, len(self.categories)))
            if category in self.categories:
                v[0, self.categories.index(category)] = 1.0
            fo = self.onehot(v)[:, None].expand_as(fo)
        fh2 = fh + self.tf_hand(fh, fo)
        fo2 = fo + self.tf_obj(fo, fh)
        return fh2, fo2

    def decode(self, hand: str, fh: torch.Tensor, fo: torch.Tensor, z: torch.Tensor):
        """z (B, latent) -> the grasp ``(t (B,3), r6 (B,6), theta (B,n))`` of ``hand``."""
        B = z.shape[0]
        x = torch.cat([fh.max(dim=1).values.expand(B, -1), fo.max(dim=1).values.expand(B, -1), z], dim=-1)
        return self.head(hand)(x)

    def posterior_z(self, fh, fo, posed_hand: torch.Tensor, obj_pts: torch.Tensor):
        """(mu, logvar) of q(z | grasp): ``posed_hand`` (B, P, 3) the hand's keypoints at the true grasps with
        their features ``fh`` (1, P, E), centred like the object points ``obj_pts`` (1, Q, 3) with ``fo``."""
        B = posed_hand.shape[0]
        pts = torch.cat([posed_hand, obj_pts.expand(B, -1, -1)], dim=1)
        feats = torch.cat([fh.expand(B, -1, -1), fo.expand(B, -1, -1)], dim=1)
        return self.posterior(pts, feats)
