"""Deterministic train/test splits by object, per category.

Within each category the objects are ordered by ``sha256(f"{seed}:{object_name}")`` (platform- and
version-independent, unlike a library RNG) and the first ``round(ratio * n)`` go to ``train``, the rest to ``test``;
a category with at least two objects always keeps at least one object on each side. An object pinned with
``objects.split`` keeps its pinned side. Every grasp of an object lands on the object's side, so test objects are
unseen in training.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import cast

from server.errors import UserError

DEFAULT_RATIO = 0.85
DEFAULT_SEED = 0


@dataclass(frozen=True)
class ObjectRef:
    name: str
    category: str
    pinned: str | None = None  # "train" | "test" | None


def _rank(seed: int, name: str) -> str:
    return hashlib.sha256(f"{seed}:{name}".encode()).hexdigest()


def validate_ratio(ratio: float) -> float:
    ratio = float(ratio)
    if not 0.0 < ratio <= 1.0:
        raise UserError(f"--split is the train fraction, in (0, 1]; got {ratio}", code="bad_split")
    return ratio


def n_train_objects(n: int, ratio: float) -> int:
    """How many of ``n`` objects go to train: ``round(ratio * n)``, leaving both sides non-empty when ``n >= 2``."""
    k = round(ratio * n)
    if n >= 2 and ratio < 1.0:
        k = min(max(k, 1), n - 1)
    return k


def split_objects(
    objects: Sequence[ObjectRef], ratio: float = DEFAULT_RATIO, seed: int = DEFAULT_SEED
) -> dict[str, str]:
    """Object name -> ``"train"`` | ``"test"``, per category (see the module docstring)."""
    ratio = validate_ratio(ratio)
    by_category: dict[str, list[ObjectRef]] = {}
    for obj in objects:
        by_category.setdefault(obj.category, []).append(obj)
    out: dict[str, str] = {}
    for category in sorted(by_category):
        members = by_category[category]
        free = sorted((o for o in members if o.pinned is None), key=lambda o: (_rank(seed, o.name), o.name))
        pinned = [o for o in members if o.pinned is not None]
        for o in pinned:
            out[o.name] = cast(str, o.pinned)
        pinned_train = sum(1 for o in pinned if o.pinned == "train")
        want_train = n_train_objects(len(members), ratio) - pinned_train
        want_train = min(max(want_train, 0), len(free))
        for i, o in enumerate(free):
            out[o.name] = "train" if i < want_train else "test"
    return out


def split_counts(assignment: Mapping[str, str], categories: Mapping[str, str]) -> dict[str, dict[str, int]]:
    """``{category: {"train": n_objects, "test": n_objects}}`` for an assignment."""
    counts: dict[str, dict[str, int]] = {}
    for name, side in sorted(assignment.items()):
        counts.setdefault(categories[name], {"train": 0, "test": 0})[side] += 1
    return counts
