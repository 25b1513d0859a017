"""Convex decomposition of an object mesh for collision (CoACD), cached by mesh hash.

MuJoCo collides the convex hull of every mesh geom, so a mug imported as one mesh would have its opening filled.
CoACD (Wei et al. 2022, approximate convex decomposition by collision-aware concavity) splits the mesh into convex
parts. The threshold is kept coarse (default 0.2 concavity) so an object decomposes in seconds, not minutes. Results
are cached under ``settings.cache_dir/coacd/<sha256>.npz``, keyed by the vertices, faces and parameters, so a second
import of the same mesh (or a test re-run) costs nothing.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import QhullError

from server.core.config import get_settings


@dataclass(frozen=True)
class DecompositionParams:
    """CoACD parameters (see the ``coacd.run_coacd`` docs); coarse defaults for interactive imports."""

    threshold: float = 0.2
    max_convex_hull: int = 16
    resolution: int = 1000
    preprocess_resolution: int = 30
    mcts_iterations: int = 60
    mcts_nodes: int = 10
    mcts_max_depth: int = 2
    seed: int = 0
    #: CoACD's manifold pre-processing remeshes on a voxel grid: at a resolution that runs in seconds it inflates the
    #: parts by ~2.5 mm per side (measured on the UniFucGrasp bottle) and on our 500-face mug CoACD's "auto" took
    #: ~9 s against ~2.5 s with "off". The default is "off"; "on" / "auto" are CoACD's modes.
    preprocess: str = "off"

    def preprocess_mode(self, mesh: trimesh.Trimesh) -> str:
        return self.preprocess


def mesh_hash(mesh: trimesh.Trimesh, params: DecompositionParams) -> str:
    """sha256 of the float64 vertices, int64 faces and the parameters: the cache key."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    h.update(json.dumps({**asdict(params), "preprocess": params.preprocess_mode(mesh)}, sort_keys=True).encode())
    h.update(b"coacd-v1")
    return h.hexdigest()


def _cache_path(key: str) -> Path:
    return get_settings().cache_dir / "coacd" / f"{key}.npz"


def _load_cached(path: Path) -> list[trimesh.Trimesh] | None:
    try:
        with np.load(path) as data:
            n = int(data["count"])
            return [trimesh.Trimesh(data[f"v{i}"], data[f"f{i}"], process=False) for i in range(n)]
    except (OSError, KeyError, ValueError):
        return None


def _store(path: Path, parts: list[trimesh.Trimesh]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays: dict[str, np.ndarray] = {"count": np.array(len(parts))}
    for i, p in enumerate(parts):
        arrays[f"v{i}"] = np.asarray(p.vertices, dtype=np.float64)
        arrays[f"f{i}"] = np.asarray(p.faces, dtype=np.int64)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
    os.close(fd)
    try:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)  # type: ignore[arg-type]  # numpy stubs: **arrays read as allow_pickle
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def convex_decomposition(
    mesh: trimesh.Trimesh, params: DecompositionParams | None = None, use_cache: bool = True
) -> tuple[list[trimesh.Trimesh], bool]:
    """Convex parts of ``mesh`` (same units and frame) and whether they came from the cache.

    Each part is the convex hull of a CoACD piece (so it is convex by construction). Parts with no volume are dropped.
    """
    params = params or DecompositionParams()
    key = mesh_hash(mesh, params)
    path = _cache_path(key)
    if use_cache and path.is_file():
        cached = _load_cached(path)
        if cached:
            return cached, True
    import coacd  # imported lazily: the module is heavy and only imports need it

    coacd.set_log_level("error")
    pieces = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)),
        threshold=params.threshold,
        max_convex_hull=params.max_convex_hull,
        preprocess_mode=params.preprocess_mode(mesh),
        preprocess_resolution=params.preprocess_resolution,
        resolution=params.resolution,
        mcts_nodes=params.mcts_nodes,
        mcts_iterations=params.mcts_iterations,
        mcts_max_depth=params.mcts_max_depth,
        seed=params.seed,
    )
    parts: list[trimesh.Trimesh] = []
    for vertices, _faces in pieces:
        if len(vertices) < 4:
            continue
        try:
            hull = trimesh.Trimesh(np.asarray(vertices, float), process=False).convex_hull
        except (QhullError, ValueError):  # a flat piece: qhull refuses it
            continue
        if hull.volume > 0:
            parts.append(hull)
    if not parts:
        parts = [mesh.convex_hull]
    if use_cache:
        _store(path, parts)
    return parts, False
