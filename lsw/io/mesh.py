"""Triangle mesh PLY output (and input) through trimesh, imported lazily."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from lsw.io.atomic import atomic_write_bytes


def write_mesh_ply(path, vertices, faces, vertex_colors=None) -> Path:
    """Write a binary PLY mesh: vertices (V,3) m, faces (F,3) int indices, vertex_colors (V,3|4)
    float in [0,1] or uint8, or None. Atomic; returns the Path."""
    import trimesh

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"write_mesh_ply({path}): vertices must be (V,3), got {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"write_mesh_ply({path}): vertices contain non-finite values")
    if f.size == 0:
        f = np.zeros((0, 3), dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"write_mesh_ply({path}): faces must be (F,3) integers, got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"write_mesh_ply({path}): face indices out of range [0, {len(v)})")
    colors = None
    if vertex_colors is not None:
        c = np.asarray(vertex_colors)
        if c.ndim != 2 or c.shape[0] != len(v) or c.shape[1] not in (3, 4):
            raise ValueError(f"write_mesh_ply({path}): vertex_colors must be (V,3|4), got {c.shape}")
        if np.issubdtype(c.dtype, np.floating):
            if not np.all(np.isfinite(c)):
                raise ValueError(f"write_mesh_ply({path}): vertex_colors contain non-finite values")
            c = np.round(np.clip(c, 0.0, 1.0) * 255.0).astype(np.uint8)
        colors = c.astype(np.uint8)
    mesh = trimesh.Trimesh(vertices=v, faces=f, vertex_colors=colors, process=False)
    data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", vertex_normal=False)
    return atomic_write_bytes(path, data)


def read_mesh(path):
    """Load a mesh file with trimesh -> trimesh.Trimesh (ValueError if it holds no triangles)."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: mesh file not found")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for broken files
        raise ValueError(f"{path}: cannot read mesh ({e})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path}: holds no triangle mesh")
    return mesh
