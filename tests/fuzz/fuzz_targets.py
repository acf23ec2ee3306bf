"""Fuzz targets of the lsw fuzz harness (see scripts/fuzz.py): a small valid seed per target and the reader
that a case runs on a mutated copy.

``TARGETS[name]``: ``read(entry)`` (entry: the seed's file or folder copy), and either ``kind`` (how
``fuzz_mutators.mutate_file`` treats a single-file seed) or ``files(folder) -> [(relative path, kind)]``
(the files of a folder seed a case may mutate), or ``mutate(path, rng, seeds)`` for a custom mutation.
Images are 16 x 12 (fx = fy = 20, cx = 7.5, cy = 5.5)."""
from __future__ import annotations

import hashlib
import json
import random
import struct
from pathlib import Path

import numpy as np

from fuzz_mutators import BYTE_MUTATORS, mutate_file

W, H = 16, 12
K = {"fx": 20.0, "fy": 20.0, "cx": 7.5, "cy": 5.5, "width": W, "height": H}
N_FRAMES = 3


# ------------------------------------------------------------------------------------------ seed images
def _encode(ext: str, img: np.ndarray) -> bytes:
    import cv2
    ok, buf = cv2.imencode(ext, img)
    assert ok, ext
    return buf.tobytes()


def _rgb(k: int, w=W, h=H) -> np.ndarray:
    rng = np.random.default_rng(k)
    return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)


def _depth16(k: int, w=W, h=H) -> np.ndarray:
    rng = np.random.default_rng(100 + k)
    return rng.integers(2000, 9000, (h, w), dtype=np.uint16)


def _exr_header(w=W, h=H) -> bytes:
    """A minimal scanline OpenEXR header (one FLOAT channel Z, no compression) and zero-filled data."""
    def attr(name, typ, value):
        return name + b"\0" + typ + b"\0" + struct.pack("<i", len(value)) + value
    hdr = b"\x76\x2f\x31\x01" + struct.pack("<I", 2)
    hdr += attr(b"channels", b"chlist", b"Z\0" + struct.pack("<iBBBBii", 2, 0, 0, 0, 0, 1, 1) + b"\0")
    hdr += attr(b"compression", b"compression", b"\0")
    hdr += attr(b"dataWindow", b"box2i", struct.pack("<iiii", 0, 0, w - 1, h - 1))
    hdr += attr(b"displayWindow", b"box2i", struct.pack("<iiii", 0, 0, w - 1, h - 1))
    hdr += attr(b"lineOrder", b"lineOrder", b"\0")
    hdr += attr(b"pixelAspectRatio", b"float", struct.pack("<f", 1.0))
    hdr += attr(b"screenWindowCenter", b"v2f", struct.pack("<ff", 0, 0))
    hdr += attr(b"screenWindowWidth", b"float", struct.pack("<f", 1.0)) + b"\0"
    table = len(hdr) + 8 * h
    offsets = b"".join(struct.pack("<Q", table + y * (8 + 4 * w)) for y in range(h))
    rows = b"".join(struct.pack("<ii", y, 4 * w) + np.full(w, 1.5, "<f4").tobytes() for y in range(h))
    return hdr + offsets + rows


def alternative_images() -> dict:
    """Images a mutation may put in place of another: other sizes, dtypes, channel counts, NaN/inf."""
    nan_depth = np.full((H, W), 1.5, np.float32)
    nan_depth[0, :4] = [np.nan, np.inf, -np.inf, -1.0]
    return {"png8_16x12": _encode(".png", _rgb(7)), "png8_20x12": _encode(".png", _rgb(8, 20, 12)),
            "png8_grey": _encode(".png", _rgb(9)[:, :, 0]), "png8_rgba": _encode(".png", np.dstack([_rgb(3), _rgb(4)[:, :, :1]])),
            "png16_16x12": _encode(".png", _depth16(5)), "png16_8x6": _encode(".png", _depth16(6, 8, 6)),
            "png16_rgb": _encode(".png", np.dstack([_depth16(1)] * 3)), "png_1x1": _encode(".png", _rgb(1, 1, 1)),
            "jpeg_16x12": _encode(".jpg", _rgb(2)), "tiff_f32": _encode(".tiff", nan_depth),
            "tiff_f64": _encode(".tiff", nan_depth.astype(np.float64)), "png16_zero": _encode(".png", np.zeros((H, W), np.uint16)),
            "exr_z": _exr_header()}


# ------------------------------------------------------------------------------------------ seed files
def _g2o_text(n=8) -> str:
    info = " ".join("1" if i == j else "0" for i in range(6) for j in range(i, 6))
    lines = [f"VERTEX_SE3:QUAT {k} {k * 0.5} 0 0 0 0 0 1" for k in range(n)]
    lines += [f"EDGE_SE3:QUAT {k} {k + 1} 0.5 0 0 0 0 0 1 {info}" for k in range(n - 1)]
    lines += [f"EDGE_SE3:QUAT 0 {n - 1} {0.5 * (n - 1)} 0 0 0 0 0 1 {info}", "FIX 0"]
    return "\n".join(lines) + "\n"


def _pose_text(k: int) -> str:
    return "\n".join(" ".join(f"{v:.6f}" for v in row) for row in np.array(
        [[1, 0, 0, 0.1 * k], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])) + "\n"


def _intrinsics_yaml(depth_scale=5000.0) -> str:
    return "".join(f"{k}: {v}\n" for k, v in K.items()) + f"depth_scale: {depth_scale}\n"


def _write(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data if isinstance(data, bytes) else data.encode())


def _checkpoint(path: Path, dataset: Path) -> None:
    from lsw.config import load_config
    from lsw.io.types import Intrinsics
    from lsw.slam.checkpoint import save_checkpoint
    from lsw.slam.system import SLAM
    slam = SLAM(load_config("synthetic"), Intrinsics(**K))
    extra = {"run": {"dataset": str(dataset), "stride": 1, "max_frames": None, "dataset_len": N_FRAMES,
                     "checkpoint_every": 1}, "gts": [np.eye(4)], "next_index": 1, "wall_s": 0.5,
             "rng": np.random.default_rng(3), "arr": np.arange(12, dtype=np.float32).reshape(3, 4)}
    save_checkpoint(slam, path, extra=extra)


def build_seeds(root: Path, targets) -> dict:
    """Write the seed of every target under ``root``; returns {target: path} plus "_images"."""
    from lsw.io.ply import write_gaussians_ply
    root.mkdir(parents=True)
    seeds = {"_images": alternative_images()}
    rng = np.random.default_rng(0)
    n = 20
    write_gaussians_ply(root / "g.ply", rng.normal(size=(n, 3)), rng.normal(size=(n, 3)) - 3,
                        rng.normal(size=(n, 4)), rng.normal(size=n), rng.uniform(size=(n, 3)))
    seeds["ply"] = root / "g.ply"
    _write(root / "graph.g2o", _g2o_text())
    seeds["g2o"] = root / "graph.g2o"
    _write(root / "cfg.yaml", "inherit_from: synthetic\ntracking:\n  iterations: 7\nmapping:\n  iterations: 3\n"
                              "run:\n  seed: 3\n  plot: false\n")
    seeds["config"] = root / "cfg.yaml"
    _write(root / "intrinsics.yaml", _intrinsics_yaml())
    seeds["intrinsics_yaml"] = root / "intrinsics.yaml"
    _write(root / "color_camera.yaml", "".join(f"{k}: {v}\n" for k, v in K.items()) +
           "T_color_depth:\n  - [1, 0, 0, -0.025]\n  - [0, 1, 0, 0]\n  - [0, 0, 1, 0]\n  - [0, 0, 0, 1]\n"
           "source: fuzz seed\n")
    seeds["color_camera_yaml"] = root / "color_camera.yaml"
    img = seeds["_images"]
    for name, key in (("image_png", "png8_16x12"), ("image_depth_png", "png16_16x12"), ("image_jpeg", "jpeg_16x12"),
                      ("image_depth_tiff", "tiff_f32"), ("image_depth_exr", "exr_z")):
        ext = {"png": ".png", "jpe": ".jpg", "tif": ".tiff", "exr": ".exr"}[key[:3]]
        _write(root / f"{name}{ext}", img[key])
        seeds[name] = root / f"{name}{ext}"

    # dataset folders, N_FRAMES frames each
    tum = root / "tum"
    for k in range(N_FRAMES):
        _write(tum / "rgb" / f"{k}.png", _encode(".png", _rgb(k)))
        _write(tum / "depth" / f"{k}.png", _encode(".png", _depth16(k)))
    _write(tum / "rgb.txt", "# colour\n" + "".join(f"{k * 0.1:.6f} rgb/{k}.png\n" for k in range(N_FRAMES)))
    _write(tum / "depth.txt", "".join(f"{k * 0.1 + 0.001:.6f} depth/{k}.png\n" for k in range(N_FRAMES)))
    _write(tum / "groundtruth.txt", "".join(f"{k * 0.1:.6f} {0.1 * k} 0 0 0 0 0 1\n" for k in range(N_FRAMES)))
    _write(tum / "intrinsics.yaml", _intrinsics_yaml())
    seeds["tum"] = tum
    rep = root / "replica"
    for k in range(N_FRAMES):
        _write(rep / "results" / f"frame{k:06d}.jpg", _encode(".jpg", _rgb(k)))
        _write(rep / "results" / f"depth{k:06d}.png", _encode(".png", _depth16(k)))
    _write(rep / "traj.txt", "".join(" ".join(_pose_text(k).split()) + "\n" for k in range(N_FRAMES)))
    seeds["replica"] = rep
    sn = root / "scannet"
    for k in range(N_FRAMES):
        _write(sn / "color" / f"{k}.jpg", _encode(".jpg", _rgb(k)))
        _write(sn / "depth" / f"{k}.png", _encode(".png", _depth16(k)))
        _write(sn / "pose" / f"{k}.txt", _pose_text(k))
    _write(sn / "intrinsic" / "intrinsic_depth.txt", "20 0 7.5 0\n0 20 5.5 0\n0 0 1 0\n0 0 0 1\n")
    seeds["scannet"] = sn
    ss = root / "7scenes"
    for k in range(N_FRAMES):
        _write(ss / f"frame-{k:06d}.color.png", _encode(".png", _rgb(k)))
        _write(ss / f"frame-{k:06d}.depth.png", _encode(".png", _depth16(k)))
        _write(ss / f"frame-{k:06d}.pose.txt", _pose_text(k))
    _write(ss / "camera-intrinsics.txt", "20 0 7.5\n0 20 5.5\n0 0 1\n")
    seeds["7scenes"] = ss
    pp = root / "scannetpp"
    names = [f"DSC{k:05d}.JPG" for k in range(N_FRAMES)]
    for k, name in enumerate(names):
        _write(pp / "dslr" / "undistorted_images" / name, _encode(".jpg", _rgb(k)))
        _write(pp / "dslr" / "undistorted_depths" / name.replace(".JPG", ".png"), _encode(".png", _depth16(k)))
    frames = [{"file_path": n, "transform_matrix": np.eye(4).tolist()} for n in names]
    _write(pp / "dslr" / "nerfstudio" / "transforms_undistorted.json", json.dumps(
        {"fl_x": 20.0, "fl_y": 20.0, "cx": 7.5, "cy": 5.5, "w": W, "h": H, "frames": frames[:2],
         "test_frames": frames[2:]}, indent=1))
    _write(pp / "dslr" / "train_test_lists.json", json.dumps({"train": names[:2], "test": names[2:]}))
    seeds["scannetpp"] = pp
    gen = root / "generic"
    for k in range(N_FRAMES):
        _write(gen / "rgb" / f"{k:04d}.png", _encode(".png", _rgb(k)))
        _write(gen / "depth" / f"{k:04d}.tiff", img["tiff_f32"])
        _write(gen / "pose" / f"{k:04d}.txt", _pose_text(k))
    _write(gen / "intrinsics.yaml", _intrinsics_yaml(1.0))
    seeds["generic"] = gen
    if "checkpoint" in targets or "resume" in targets:
        (root / "ckpt").mkdir()
        _checkpoint(root / "ckpt" / "checkpoint.pkl", tum)
        seeds["checkpoint"] = root / "ckpt" / "checkpoint.pkl"
        seeds["resume"] = root / "ckpt"
    return seeds


# ------------------------------------------------------------------------------------------ readers
def _read_dataset(root: Path, **options) -> None:
    from lsw.io.datasets import open_dataset
    ds = open_dataset(root, **options)
    for _ in ds:
        pass
    _ = ds.gt_poses, ds.timestamps


def _folder_files(folder: Path) -> list[tuple[str, str]]:
    kinds = {".txt": "text", ".yaml": "yaml", ".json": "json", ".png": "image", ".jpg": "image", ".JPG": "image",
             ".tiff": "image", ".pkl": "ckpt"}
    return [(str(p.relative_to(folder)), kinds.get(p.suffix, "bin")) for p in sorted(folder.rglob("*")) if p.is_file()]


def _mutate_checkpoint(path: Path, r: random.Random, seeds=None) -> list[str]:
    """Raw bytes (the checksum catches them), or a payload / header mutation with a valid checksum, so
    the mutated pickle reaches the restricted unpickler."""
    from lsw.slam.checkpoint import MAGIC
    data = path.read_bytes() if path.exists() else b""
    try:
        head_end = data.index(b"\n", len(MAGIC)) + 1
        header, payload = json.loads(data[len(MAGIC):head_end]), data[head_end:]
        assert isinstance(header, dict)
    except (ValueError, UnicodeDecodeError, AssertionError):   # already mutated beyond recognition
        return mutate_file(path, "bin", r)
    u = r.random()
    if u < 0.3:
        return mutate_file(path, "bin", r)
    done = []
    if u < 0.85:
        for _ in range(r.choice([1, 1, 2])):
            payload, what = r.choice(BYTE_MUTATORS)(payload, r)
            done.append(f"payload:{what}")
        header["payload_bytes"] = len(payload)
        header["payload_sha256"] = hashlib.sha256(payload).hexdigest()
    else:
        key, value = r.choice([("payload_bytes", 10 ** 12), ("payload_bytes", -1), ("payload_bytes", "12"),
                               ("format", "1"), ("lsw_version", None), ("payload_sha256", 5), ("frames", [1] * 9)])
        header[key] = value
        done.append(f"header:{key}={value!r}")
    path.write_bytes(MAGIC + json.dumps(header).encode() + b"\n" + payload)
    return done


def _read_checkpoint(path: Path) -> None:
    from lsw.slam.checkpoint import read_checkpoint
    read_checkpoint(path)


def _read_resume(folder: Path) -> None:
    from lsw.slam.checkpoint import open_resume
    open_resume(folder)


def _lsw(name):
    def read(path):
        if name == "ply":
            from lsw.io.ply import read_gaussians_ply
            return read_gaussians_ply(path)
        if name == "g2o":
            from lsw.slam.pgo.g2o import read_g2o
            return read_g2o(path)
        if name == "config":
            from lsw.config import load_config
            return load_config(str(path))
        if name == "intrinsics_yaml":
            from lsw.io.datasets.tum import load_intrinsics_yaml
            return load_intrinsics_yaml(path)
        if name == "color_camera_yaml":
            from lsw.io.color_camera import read_color_camera
            return read_color_camera(path)
        from lsw.io import images
        if name == "color":
            return images.read_color(path)
        return images.read_depth(path, 5000.0 if path.suffix == ".png" else 1.0)
    return read


TARGETS = {
    "ply": {"kind": "ply", "read": _lsw("ply")},
    "g2o": {"kind": "g2o", "read": _lsw("g2o")},
    "config": {"kind": "yaml", "read": _lsw("config")},
    "intrinsics_yaml": {"kind": "yaml", "read": _lsw("intrinsics_yaml")},
    "color_camera_yaml": {"kind": "yaml", "read": _lsw("color_camera_yaml")},
    "image_png": {"kind": "image", "read": _lsw("color")},
    "image_jpeg": {"kind": "image", "read": _lsw("color")},
    "image_depth_png": {"kind": "image", "read": _lsw("depth")},
    "image_depth_tiff": {"kind": "image", "read": _lsw("depth")},
    "image_depth_exr": {"kind": "image", "read": _lsw("depth"), "seed_may_fail": True},
    "tum": {"files": _folder_files, "read": _read_dataset},
    "replica": {"files": _folder_files, "read": lambda p: _read_dataset(p, intrinsics=K, depth_scale=5000.0)},
    "scannet": {"files": _folder_files, "read": _read_dataset},
    "7scenes": {"files": _folder_files, "read": _read_dataset},
    "scannetpp": {"files": _folder_files, "read": _read_dataset},
    "generic": {"files": _folder_files, "read": _read_dataset},
    "checkpoint": {"mutate": _mutate_checkpoint, "read": _read_checkpoint},
    "resume": {"files": lambda folder: [("checkpoint.pkl", "ckpt")], "read": _read_resume,
               "mutate_file": lambda path, kind, r, images: _mutate_checkpoint(path, r)},
}
