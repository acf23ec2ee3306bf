"""Atomic writes, TUM trajectories, the 3DGS PLY (incl. OpenCV's reader) and mesh PLY."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from lsw.geometry import quat_to_rotmat, se3_exp
from lsw.io.atomic import atomic_open, atomic_write_bytes
from lsw.io.mesh import read_mesh, write_mesh_ply
from lsw.io.ply import C0, PROPERTIES, read_gaussians_ply, write_gaussians_ply
from lsw.io.trajectory import read_tum_trajectory, write_tum_trajectory


# ---- atomic -------------------------------------------------------------------------------------
def test_atomic_replace_and_failure_keeps_old(tmp_path):
    p = tmp_path / "out.txt"
    atomic_write_bytes(p, b"old")
    assert p.read_bytes() == b"old"
    assert stat.S_IMODE(p.stat().st_mode) & 0o044  # not the 0600 of a bare mkstemp
    with pytest.raises(RuntimeError):
        with atomic_open(p, "w") as f:
            f.write("partial new content")
            raise RuntimeError("boom")
    assert p.read_bytes() == b"old"
    assert sorted(os.listdir(tmp_path)) == ["out.txt"]  # temp file removed
    with atomic_open(p, "w") as f:
        f.write("new\n")
    assert p.read_text() == "new\n" and sorted(os.listdir(tmp_path)) == ["out.txt"]
    with pytest.raises(FileNotFoundError):
        atomic_write_bytes(tmp_path / "missing" / "x.bin", b"")
    with pytest.raises(ValueError):
        with atomic_open(p, "a"):
            pass


# ---- TUM trajectory -----------------------------------------------------------------------------
def _traj(n, seed=0):
    r = np.random.default_rng(seed)
    P = np.stack([se3_exp(np.concatenate([r.normal(0, 2, 3), r.normal(0, 1.5, 3)])) for _ in range(n)])
    t = 1305031102.175304 + np.arange(n) / 30.0
    return t, P


def test_tum_trajectory_round_trip_and_format(tmp_path):
    t, P = _traj(20)
    p = write_tum_trajectory(tmp_path / "est.txt", t, P)
    text = p.read_text()
    lines = text.split("\n")
    assert text.endswith("\n") and lines[-1] == "" and len(lines) == 21
    for line in lines[:-1]:
        assert line == line.strip() and "  " not in line and len(line.split(" ")) == 8
    t2, P2 = read_tum_trajectory(p)
    np.testing.assert_array_equal(t2, t)  # exact timestamps
    np.testing.assert_allclose(P2, P, atol=1e-12)
    arr = np.loadtxt(p)  # what evo's file_interface does for TUM files
    assert arr.shape == (20, 8)
    q = arr[:, [7, 4, 5, 6]]  # qw qx qy qz
    np.testing.assert_allclose(quat_to_rotmat(q), P[:, :3, :3], atol=1e-12)
    np.testing.assert_allclose(arr[:, 1:4], P[:, :3, 3], atol=1e-12)


def test_tum_trajectory_rejects_bad_input(tmp_path):
    t, P = _traj(3)
    bad = P.copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(ValueError, match="pose 1 is not finite"):
        write_tum_trajectory(tmp_path / "a.txt", t, bad)
    bad = P.copy()
    bad[2, :3, :3] *= 1.1
    with pytest.raises(ValueError, match="not rigid"):
        write_tum_trajectory(tmp_path / "a.txt", t, bad)
    with pytest.raises(ValueError, match="timestamps"):
        write_tum_trajectory(tmp_path / "a.txt", t[:2], P)
    with pytest.raises(ValueError):
        write_tum_trajectory(tmp_path / "a.txt", t, P[:, :3])
    assert not (tmp_path / "a.txt").exists()
    with pytest.raises(FileNotFoundError):
        read_tum_trajectory(tmp_path / "none.txt")
    for content, msg in [("1 2 3\n", ":1: expected 8"), ("# c\n\n1 0 0 0 0 0 0 x\n", ":3: non-numeric"),
                         ("1 0 0 nan 0 0 0 1\n", "non-finite"), ("1 0 0 0 0 0 0 0\n", "zero quaternion")]:
        (tmp_path / "b.txt").write_text(content)
        with pytest.raises(ValueError, match=msg):
            read_tum_trajectory(tmp_path / "b.txt")
    (tmp_path / "c.txt").write_text("# t x y z qx qy qz qw\n1.5,1,2,3,0,0,0,2\n")
    ts, Ps = read_tum_trajectory(tmp_path / "c.txt")
    expected = np.eye(4)
    expected[:3, 3] = [1, 2, 3]
    assert ts.tolist() == [1.5] and np.allclose(Ps[0], expected)


# ---- 3DGS PLY -----------------------------------------------------------------------------------
def _gaussians(n, seed=0):
    r = np.random.default_rng(seed)
    return dict(means=r.normal(size=(n, 3)).astype(np.float32),
                log_scales=(r.normal(size=(n, 3)) - 3).astype(np.float32),
                quats=r.normal(size=(n, 4)).astype(np.float32),
                opacity_logits=r.normal(size=n).astype(np.float32),
                colors=r.uniform(size=(n, 3)).astype(np.float32))


def test_gaussian_ply_round_trip_and_header(tmp_path):
    g = _gaussians(500)
    p = write_gaussians_ply(tmp_path / "g.ply", **g)
    raw = p.read_bytes()
    head = raw[: raw.index(b"end_header\n") + len(b"end_header\n")].decode()
    assert head.startswith("ply\nformat binary_little_endian 1.0\nelement vertex 500\n")
    assert [ln.split()[2] for ln in head.splitlines() if ln.startswith("property")] == PROPERTIES
    assert all(ln.startswith("property float ") for ln in head.splitlines() if ln.startswith("property"))
    assert len(raw) == len(head) + 500 * 17 * 4
    r = read_gaussians_ply(p)
    for k in ("means", "log_scales", "quats", "opacity_logits"):
        assert r[k].dtype == np.float32
        np.testing.assert_array_equal(r[k], g[k])  # bit-exact
    hi = g["colors"] >= 0.25
    np.testing.assert_array_equal(r["colors"][hi], g["colors"][hi])
    np.testing.assert_allclose(r["colors"], g["colors"], atol=4e-8, rtol=0)
    # stored f_dc is the SH0 coefficient
    rec = np.frombuffer(raw[len(head):], dtype=np.dtype([(q, "<f4") for q in PROPERTIES]))
    np.testing.assert_allclose(rec["f_dc_1"], (g["colors"][:, 1] - 0.5) / C0, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(rec["nx"], 0)
    # zero Gaussians also round-trip
    empty = {k: v[:0] for k, v in g.items()}
    r0 = read_gaussians_ply(write_gaussians_ply(tmp_path / "e.ply", **empty))
    assert r0["means"].shape == (0, 3)


def test_opencv_reads_our_ply(tmp_path):
    import cv2
    if not hasattr(cv2, "loadGaussianSplats"):
        pytest.skip("this OpenCV has no loadGaussianSplats")
    g = _gaussians(64, 1)
    p = write_gaussians_ply(tmp_path / "g.ply", **g)
    s = np.asarray(cv2.loadGaussianSplats(str(p)))
    # layout: x y z, covariance xx xy xz yy yz zz, r g b, opacity
    assert s.shape == (64, 13)
    np.testing.assert_allclose(s[:, :3], g["means"], atol=1e-6)
    np.testing.assert_allclose(s[:, 9:12], g["colors"], atol=1e-5)
    np.testing.assert_allclose(s[:, 12], 1 / (1 + np.exp(-g["opacity_logits"].astype(np.float64))), atol=1e-5)
    R = quat_to_rotmat(g["quats"].astype(np.float64))
    cov = R @ (np.exp(2 * g["log_scales"].astype(np.float64))[:, :, None] * np.transpose(R, (0, 2, 1)))
    six = cov[:, [0, 0, 0, 1, 1, 2], [0, 1, 2, 1, 2, 2]]
    np.testing.assert_allclose(s[:, 3:9], six, rtol=1e-4, atol=1e-9)


def _ply(path, header_lines, data=b""):
    path.write_bytes(("\n".join(header_lines) + "\nend_header\n").encode() + data)
    return path


def test_ply_reader_checks_header(tmp_path):
    props = [f"property float {q}" for q in PROPERTIES]
    good = ["ply", "format binary_little_endian 1.0", "element vertex 2", *props]
    data = np.zeros(2 * 17, "<f4").tobytes()
    read_gaussians_ply(_ply(tmp_path / "ok.ply", good, data))
    cases = [
        (["ply", "format ascii 1.0", "element vertex 2", *props], data, "format"),
        (["ply", "format binary_big_endian 1.0", "element vertex 2", *props], data, "format"),
        (good, data[:-4], "file has"),  # truncated
        (good, data + b"xx", "file has"),  # trailing bytes
        (["ply", "format binary_little_endian 1.0", "element vertex 1000000000000", *props], data, "declares"),
        (["ply", "format binary_little_endian 1.0", "element vertex 2", *props[:-1]], data, "missing properties rot_3"),
        (["ply", "format binary_little_endian 1.0", "element vertex 2", "property list uchar int vertex_indices"],
         data, "list"),
        (["ply", "format binary_little_endian 1.0", "element vertex 2", "property float128 x"], data,
         "unknown property type"),
        (["ply", "format binary_little_endian 1.0", "element face 2", *props], data, "first PLY element"),
        (["ply", "format binary_little_endian 1.0", "element vertex -2", *props], data, "negative"),
        (["xyz"], data, "not a PLY"),
    ]
    for k, (header, payload, msg) in enumerate(cases):
        with pytest.raises(ValueError, match=msg):
            read_gaussians_ply(_ply(tmp_path / f"bad{k}.ply", header, payload))
    (tmp_path / "noend.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\n" + b"comment x\n" * 8000)
    with pytest.raises(ValueError, match="end_header"):
        read_gaussians_ply(tmp_path / "noend.ply")
    with pytest.raises(FileNotFoundError):
        read_gaussians_ply(tmp_path / "missing.ply")


def test_ply_reader_accepts_reference_3dgs_layout(tmp_path):
    """The reference 3DGS code also writes f_rest_0..44; extra properties are ignored."""
    g = _gaussians(5, 2)
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"] + [f"f_rest_{i}" for i in range(45)] + \
        ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]
    rec = np.zeros(5, dtype=np.dtype([(q, "<f4") for q in names]))
    for i, a in enumerate("xyz"):
        rec[a] = g["means"][:, i]
        rec[f"scale_{i}"] = g["log_scales"][:, i]
        rec[f"f_dc_{i}"] = (g["colors"][:, i] - 0.5) / C0
    for i in range(4):
        rec[f"rot_{i}"] = g["quats"][:, i]
    rec["opacity"] = g["opacity_logits"]
    p = _ply(tmp_path / "ref.ply", ["ply", "format binary_little_endian 1.0", "comment made by 3dgs",
                                    "element vertex 5", *[f"property float {q}" for q in names]], rec.tobytes())
    r = read_gaussians_ply(p)
    np.testing.assert_array_equal(r["means"], g["means"])
    np.testing.assert_allclose(r["colors"], g["colors"], atol=1e-6)


def test_gaussian_ply_writer_rejects_bad_input(tmp_path):
    g = _gaussians(4)
    for key, value in [("means", np.zeros((4, 2))), ("quats", np.zeros((3, 4))), ("opacity_logits", np.zeros(5))]:
        with pytest.raises(ValueError, match=key):
            write_gaussians_ply(tmp_path / "x.ply", **{**g, key: value})
    bad = g["means"].copy()
    bad[0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        write_gaussians_ply(tmp_path / "x.ply", **{**g, "means": bad})
    assert not (tmp_path / "x.ply").exists()


# ---- mesh ---------------------------------------------------------------------------------------
def test_mesh_ply_round_trip(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    c = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.5, 0.5, 0.5]])
    p = write_mesh_ply(tmp_path / "m.ply", v, f, vertex_colors=c)
    assert p.read_bytes().startswith(b"ply\nformat binary_little_endian")
    m = read_mesh(p)
    np.testing.assert_allclose(m.vertices, v)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.visual.vertex_colors[:, :3], np.round(c * 255).astype(np.uint8))
    with pytest.raises(ValueError, match="out of range"):
        write_mesh_ply(tmp_path / "bad.ply", v, f + 1)
    with pytest.raises(ValueError, match="vertices"):
        write_mesh_ply(tmp_path / "bad.ply", v[:, :2], f)
    with pytest.raises(ValueError, match="vertex_colors"):
        write_mesh_ply(tmp_path / "bad.ply", v, f, vertex_colors=c[:2])
    assert not (tmp_path / "bad.ply").exists()
    (tmp_path / "junk.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(ValueError, match="junk.ply"):
        read_mesh(tmp_path / "junk.ply")
