#!/usr/bin/env python
"""Memory and time of the 1 cm block-sparse TSDF (lsw.kernels.tsdf_sparse) on a whole synthetic room; writes JSON.

Scene: an axis-aligned room of --room (default 10x10x3 m) with six furniture boxes, ray cast to depth
(lsw.kernels.mesh_raycast) along a loop trajectory (camera 1.4 m high on a circle of 35 % of the room's
half-width, looking outwards and 25° down, one turn plus a second turn looking 15° up); fused at --voxel
(default 0.01 m, trunc 4 voxels) and meshed. Reported: blocks, pool bytes, peak device bytes of the volume
(pool segments + one meshing chunk), the process's max RSS, the bytes a dense grid of the room's box would
need, integration and meshing time, and the mesh's distance to the analytic surface (99th percentile).

    python scripts/bench_tsdf_room.py                         # CPU, 10x10x3 m at 1 cm, 120 frames 320x240
    python scripts/bench_tsdf_room.py --device cuda:0 --frames 600 --size 640x480
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def room_scene(lx, ly, lz):
    import trimesh

    def box(lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        b = trimesh.creation.box(extents=hi - lo)
        b.apply_translation((lo + hi) / 2)
        return b, (lo, hi)

    boxes = [box((0, 0, 0), (lx, ly, lz))]
    rng = np.random.default_rng(0)
    for _ in range(6):
        c = rng.uniform([0.1 * lx, 0.1 * ly], [0.9 * lx, 0.9 * ly])
        s = rng.uniform([0.4, 0.4, 0.4], [1.5, 1.0, 1.2])
        boxes.append(box((c[0] - s[0] / 2, c[1] - s[1] / 2, 0.0), (c[0] + s[0] / 2, c[1] + s[1] / 2, s[2])))
    mesh = trimesh.util.concatenate([b for b, _ in boxes])
    return mesh, [lohi for _, lohi in boxes]


def dist_to_boxes(p, boxes):
    d = np.full(len(p), np.inf)
    for lo, hi in boxes:
        inside = np.all((p >= lo) & (p <= hi), axis=1)
        d_in = np.minimum(p - lo, hi - p).min(axis=1)
        d_out = np.linalg.norm(np.maximum(np.maximum(lo - p, p - hi), 0.0), axis=1)
        d = np.minimum(d, np.where(inside, d_in, d_out))
    return d


def trajectory(n, lx, ly):
    from lsw.eval.mesh_metrics import view_matrix

    poses = []
    r = 0.35 * min(lx, ly) / 2
    for i in range(n):
        a = 4 * np.pi * i / n
        pitch = -0.44 if i < n // 2 else 0.26
        pos = np.array([lx / 2 + r * np.cos(a), ly / 2 + r * np.sin(a), 1.4])
        fwd = np.array([np.cos(a + 0.3), np.sin(a + 0.3), np.tan(pitch)])
        poses.append(view_matrix(fwd, (0.0, 0.0, -1.0), pos))
    return poses


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--room", default="10x10x3")
    ap.add_argument("--voxel", type=float, default=0.01)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--no-color", action="store_true")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    import warp as wp

    from lsw.kernels.mesh_raycast import MeshRaycaster
    from lsw.kernels.tsdf_sparse import SparseTSDFVolume

    dev = wp.get_device(args.device)
    lx, ly, lz = (float(v) for v in args.room.lower().split("x"))
    w, h = (int(v) for v in args.size.lower().split("x"))
    f = 0.8 * w
    K = (f, f, (w - 1) / 2, (h - 1) / 2)
    mesh, boxes = room_scene(lx, ly, lz)
    rc = MeshRaycaster(mesh.vertices, mesh.faces, dev)
    poses = trajectory(args.frames, lx, ly)
    vol = SparseTSDFVolume(args.voxel, 4 * args.voxel, device=dev, with_color=not args.no_color,
                           origin=(-0.05, -0.05, -0.05))
    rgb = None if args.no_color else np.full((h, w, 3), 0.5, np.float32)
    t_int = 0.0
    for i, T in enumerate(poses):
        depth = rc.render_depth(T, *K, w, h)
        t0 = time.perf_counter()
        vol.integrate(depth, rgb, *K, T)
        wp.synchronize_device(dev)
        t_int += time.perf_counter() - t0
        if (i + 1) % max(1, args.frames // 10) == 0:
            print(f"frame {i + 1}/{args.frames}: {vol.num_blocks} blocks, {vol.nbytes / 2**20:.0f} MiB", flush=True)
    t0 = time.perf_counter()
    v, faces, _ = vol.extract_mesh()
    t_mesh = time.perf_counter() - t0
    d = dist_to_boxes(v, boxes) if len(v) else np.zeros(1)
    dense_nodes = int(np.prod(np.floor(np.array([lx, ly, lz]) / args.voxel) + 1))
    doc = {
        "what": "block-sparse TSDF of a whole room: memory and time",
        "command": "python scripts/bench_tsdf_room.py " + " ".join(argv if argv is not None else sys.argv[1:]),
        "device": str(dev), "device_name": dev.name, "room_m": [lx, ly, lz], "voxel_m": args.voxel,
        "trunc_m": vol.trunc, "frames": args.frames, "size": [w, h], "with_color": vol.with_color,
        "block_size": vol.B, "chunk_blocks": vol.chunk_blocks,
        "num_blocks": vol.num_blocks, "allocated_nodes": vol.num_blocks * vol.B ** 3,
        "used_block_bytes": vol.used_nbytes, "pool_bytes": vol.nbytes, "peak_volume_bytes": vol.peak_nbytes,
        "max_rss_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "dense_grid_nodes": dense_nodes, "dense_grid_bytes": dense_nodes * vol.node_bytes,
        "integrate_s_per_frame": t_int / args.frames, "extract_mesh_s": t_mesh,
        "mesh_vertices": int(len(v)), "mesh_faces": int(len(faces)),
        "mesh_dist_to_surface_p99_m": float(np.percentile(d, 99)), "mesh_dist_to_surface_mean_m": float(d.mean()),
    }
    if dev.is_cuda:
        doc["device_mempool_high_bytes"] = int(wp.get_mempool_used_mem_high(dev))
    out = Path(args.out) if args.out else ROOT / "bench_results" / f"tsdf_room_{'cuda' if dev.is_cuda else 'cpu'}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(json.dumps(doc, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
