"""g2o reader/writer: formats, id mapping, untrusted-input errors, atomic writes, the `lsw pgo` command."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from lsw.geometry import rotmat_to_quat, se3_exp
from lsw.slam.pgo.g2o import format_g2o, read_g2o, write_g2o
from lsw.slam.pgo.graph import Edge, PoseGraph, rotmat_to_quat_b

REPO = Path(__file__).resolve().parents[1]
INFO21 = "1 0 0 0 0 0 2 0 0 0 0 3 0 0 0 40 0 0 50 0 60"


def _write(tmp_path, text, name="g.g2o"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_read_tiny_grid(shared_dir):
    g = read_g2o(shared_dir / "data/g2o/tinyGrid3D.g2o")
    assert g.num_nodes == 9 and len(g.edges) == 11
    assert g.node_ids == list(range(9))
    g.validate()
    for e in g.edges:
        assert np.allclose(e.information, e.information.T)


def test_info_order_is_translation_first(tmp_path):
    p = _write(tmp_path, "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                         f"EDGE_SE3:QUAT 0 1 1 2 3 0 0 0.7071067811865476 0.7071067811865476 {INFO21}\n")
    g = read_g2o(p)
    e = g.edges[0]
    # g2o lists I11..I16, I22..I26, ...: diag = 1, 2, 3 (translation x y z), 40, 50, 60 (rotation)
    assert np.allclose(np.diag(e.information), [1, 2, 3, 40, 50, 60])
    assert np.allclose(e.T_ij[:3, 3], [1, 2, 3])
    assert np.allclose(e.T_ij[:3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)  # qz = qw: 90° about z
    assert not e.is_loop


def test_roundtrip_and_id_mapping(tmp_path, rng):
    ids = [10, 3, 7]
    poses = np.stack([se3_exp(rng.normal(size=6)) for _ in ids])
    lines = []
    for vid, T in zip(ids, poses):
        g0 = PoseGraph(T[None], [], [vid])
        lines.append(format_g2o(g0).strip())
    Z = se3_exp(rng.normal(size=6))
    lines.append("EDGE_SE3:QUAT 3 10 " + " ".join(format_g2o(PoseGraph(Z[None], [], [0])).split()[2:]) + " " + INFO21)
    p = _write(tmp_path, "\n".join(lines) + "\n")
    g = read_g2o(p)
    assert g.node_ids == [3, 7, 10]
    assert np.allclose(g.poses, poses[[1, 2, 0]], atol=1e-12)
    e = g.edges[0]
    assert (e.i, e.j) == (0, 2) and e.is_loop
    assert np.allclose(e.T_ij, Z, atol=1e-12)
    out = tmp_path / "out.g2o"
    write_g2o(out, g)
    g2 = read_g2o(out)
    assert g2.node_ids == [3, 7, 10]
    assert np.allclose(g2.poses, g.poses, atol=1e-14)
    assert np.array_equal(g2.edges[0].information, e.information)
    assert np.allclose(g2.edges[0].T_ij, e.T_ij, atol=1e-14)
    assert sorted(x.name for x in tmp_path.iterdir()) == ["g.g2o", "out.g2o"]  # no temp files left


def test_write_overwrites_atomically(tmp_path):
    g = PoseGraph(np.tile(np.eye(4), (2, 1, 1)), [Edge(0, 1, np.eye(4), np.eye(6))])
    out = tmp_path / "o.g2o"
    out.write_text("old")
    write_g2o(out, g)
    assert read_g2o(out).num_nodes == 2


V0 = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n"
V1 = "VERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"


@pytest.mark.parametrize("text, msg", [
    (V0 + V1 + f"EDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 {INFO21}\n", ":3: edge names vertex 5"),
    (V0 + "VERTEX_SE3:QUAT 1 1 0 0 0 0 1\n", ":2: VERTEX_SE3:QUAT needs 8 fields"),
    (V0 + V1 + f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {INFO21} 7\n", ":3: EDGE_SE3:QUAT needs 30 fields"),
    (V0 + "VERTEX_SE3:QUAT 1 nan 0 0 0 0 0 1\n", ":2: VERTEX_SE3:QUAT: non-finite"),
    (V0 + "VERTEX_SE3:QUAT 1 1e999 0 0 0 0 0 1\n", ":2: VERTEX_SE3:QUAT: non-finite"),
    (V0 + "VERTEX_SE3:QUAT 1 abc 0 0 0 0 0 1\n", ":2: VERTEX_SE3:QUAT: non-numeric"),
    (V0 + "VERTEX_SE3:QUAT 1 0 0 0 0 0 0 0\n", ":2: zero quaternion"),
    (V0 + V0, ":2: duplicate vertex id 0"),
    (V0 + "VERTEX_SE3:QUAT -4 0 0 0 0 0 0 1\n", ":2: vertex id -4 out of range"),
    (V0 + "VERTEX_SE3:QUAT 1.5 0 0 0 0 0 0 1\n", ":2: vertex id '1.5' is not an integer"),
    (V0 + V1 + f"EDGE_SE3:QUAT 1 1 1 0 0 0 0 0 1 {INFO21}\n", ":3: edge connects vertex 1 to itself"),
    (V0 + "VERTEX_SE2 1 0 0 0\n", ":2: unsupported g2o tag"),
    ("# only a comment\n", "no VERTEX_SE3:QUAT lines"),
])
def test_bad_files(tmp_path, text, msg):
    p = _write(tmp_path, text, "bad.g2o")
    with pytest.raises(ValueError) as exc:
        read_g2o(p)
    assert "bad.g2o" in str(exc.value) and msg in str(exc.value)


E01 = f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {INFO21}\n"


@pytest.mark.parametrize("text, msg", [
    # the earliest bad line is reported, whatever kind of error comes later
    (V0 + "FOO 1\n" + "VERTEX_SE3:QUAT 1 1 0 0 0 0 1\n", ":2: unsupported g2o tag 'FOO'"),
    (V0 + "VERTEX_SE3:QUAT 1 1 0 0 0 0 1\n" + "FOO 1\n", ":2: VERTEX_SE3:QUAT needs 8 fields"),
    (V0 + V1 + V0 + "VERTEX_SE3:QUAT x 0 0 0 0 0 0 1\n", ":3: duplicate vertex id 0 (first on line 1)"),
    (V0 + "VERTEX_SE3:QUAT x 0 0 0 0 0 0 1\n" + V0, ":2: vertex id 'x' is not an integer"),
    (V0 + V1 + "VERTEX_SE3:QUAT 2 0 0 0 0 0 0 1\n" + V1, ":4: duplicate vertex id 1 (first on line 2)"),
    # two records on one line, comments and blank lines counted, CRLF and CR line ends
    (V0.strip() + " " + V1, ":1: VERTEX_SE3:QUAT needs 8 fields, got 17"),
    ("# c\r\n\r\n" + V0.replace("\n", "\r\n") + "VERTEX_SE3:QUAT 1 nan 0 0 0 0 0 1\r\n", ":4: VERTEX_SE3:QUAT: non-finite"),
    (V0.replace("\n", "\r") + "\r" + "VERTEX_SE3:QUAT 1 0 0 0 0 0 0\r", ":3: VERTEX_SE3:QUAT needs 8 fields"),
    # edge ids: the first id is checked before the second; ids beyond int64 are out of range, not an overflow
    (V0 + V1 + f"EDGE_SE3:QUAT 0 1.5 1 0 0 0 0 0 1 {INFO21}\n", ":3: vertex id '1.5' is not an integer"),
    (V0 + V1 + f"EDGE_SE3:QUAT -1 z 1 0 0 0 0 0 1 {INFO21}\n", ":3: vertex id -1 out of range"),
    (V0 + "VERTEX_SE3:QUAT 99999999999999999999 0 0 0 0 0 0 1\n", ":2: vertex id 99999999999999999999 out of range"),
    (V0 + V1 + E01 + f"EDGE_SE3:QUAT 1 1 1 0 0 0 0 0 1 {INFO21}\n" + "BAR\n", ":4: edge connects vertex 1 to itself"),
    # numbers are checked after the line structure, vertices before edges, then missing vertices
    (V0 + V1 + E01.replace(" 1 0 0 0 0 0 1 ", " 1 0 0 0 0 0 q ") + "VERTEX_SE3:QUAT 2 0 0 0 0 0 0 0\n",
     ":4: zero quaternion"),
    (V0 + f"EDGE_SE3:QUAT 0 7 1 0 0 0 0 0 1 {INFO21}\n" + E01.replace(" 40 ", " inf ") + V1, ":3: EDGE_SE3:QUAT: non-finite"),
    (V0 + f"EDGE_SE3:QUAT 0 7 1 0 0 0 0 0 1 {INFO21}\n" + E01 + V1, ":2: edge names vertex 7"),
    (V0 + V1 + f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 0 {INFO21}\n", ":3: zero quaternion"),
])
def test_bad_files_vectorised_reader(tmp_path, text, msg):
    """The reader checks whole record blocks at once; errors still name the first offending line."""
    p = tmp_path / "bad.g2o"
    p.write_bytes(text.encode("ascii"))
    with pytest.raises(ValueError) as exc:
        read_g2o(p)
    assert str(exc.value).startswith(f"{p}:")
    assert msg in str(exc.value) and len(str(exc.value).splitlines()) == 1


def test_forward_references_fix_and_comments(tmp_path):
    p = _write(tmp_path, "# header\n" + E01 + "FIX 0\n\n" + "  " + V1 + V0 + "#VERTEX_SE3:QUAT 9 0 0 0 0 0 0 1\n")
    g = read_g2o(p)
    assert g.node_ids == [0, 1] and len(g.edges) == 1
    e = g.edges[0]
    assert (e.i, e.j, e.is_loop) == (0, 1, False)
    assert np.allclose(g.poses[1][:3, 3], [1, 0, 0]) and np.allclose(np.diag(e.information), [1, 2, 3, 40, 50, 60])


def _format_reference(graph, poses):
    """The line-by-line writer the vectorised one replaced (repr of every float)."""
    def xyzq(T):
        q = rotmat_to_quat(T[:3, :3])
        return [repr(float(v)) for v in (T[0, 3], T[1, 3], T[2, 3], q[1], q[2], q[3], q[0])]
    ids = graph.node_ids
    lines = [" ".join(["VERTEX_SE3:QUAT", str(int(v))] + xyzq(T)) for v, T in zip(ids, poses)]
    for e in graph.edges:
        up = e.information[np.triu_indices(6)]
        lines.append(" ".join(["EDGE_SE3:QUAT", str(ids[e.i]), str(ids[e.j])] + xyzq(e.T_ij)
                              + [repr(float(v)) for v in up]))
    return "\n".join(lines) + "\n"


def test_format_matches_line_by_line_writer(rng):
    n = 40
    poses = np.stack([se3_exp(rng.normal(size=6) * s) for s in np.geomspace(1e-9, 3.0, n)])
    poses[0, :3, 3] = [-0.0, 1e-300, 1e17]
    poses[1, :3, :3] = np.diag([1.0, -1.0, -1.0])  # the quaternion branches off the trace
    poses[2, :3, :3] = np.diag([-1.0, 1.0, -1.0])
    poses[3, :3, :3] = np.diag([-1.0, -1.0, 1.0])
    edges = []
    for k in range(n - 1):
        A = rng.normal(size=(6, 6))
        info = A @ A.T if k % 2 else np.diag([1e4, 1e4, 1e4, -0.0, 0.1, 1 / 3])
        edges.append(Edge(k, k + 1, se3_exp(rng.normal(size=6)), info))
    g = PoseGraph(poses, edges, node_ids=[3 * k + 7 for k in range(n)])
    text = format_g2o(g)
    assert text == _format_reference(g, poses)
    assert np.array_equal(rotmat_to_quat_b(poses[:, :3, :3]), rotmat_to_quat(poses[:, :3, :3]))


def test_cli_pgo_imports_no_warp(tmp_path):
    """`lsw pgo` needs NumPy and SciPy only: Warp (~1 s of import), OpenCV, matplotlib, trimesh stay unloaded."""
    p = _write(tmp_path, V0 + V1 + "VERTEX_SE3:QUAT 2 2 0 0 0 0 0 1\n" + E01
               + f"EDGE_SE3:QUAT 1 2 1 0 0 0 0 0 1 {INFO21}\n" + f"EDGE_SE3:QUAT 0 2 2 0 0 0 0 0 1 {INFO21}\n")
    out = tmp_path / "o.g2o"
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "lsw", "pgo", str(p), str(out), "--init", "chordal"],
                          capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "wrote" in proc.stdout and read_g2o(out).num_nodes == 3
    imported = {line.rsplit("|", 1)[1].strip().split(".")[0]
                for line in proc.stderr.splitlines() if line.startswith("import time:") and "|" in line}
    assert {"numpy", "scipy", "lsw"} <= imported
    assert not imported & {"warp", "cv2", "matplotlib", "trimesh"}, sorted(imported & {"warp", "cv2", "matplotlib", "trimesh"})


def test_huge_vertex_ids_do_not_allocate(tmp_path):
    p = _write(tmp_path, "VERTEX_SE3:QUAT 4000000000000 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 9 1 0 0 0 0 0 1\n"
                         f"EDGE_SE3:QUAT 9 4000000000000 -1 0 0 0 0 0 1 {INFO21}\n")
    g = read_g2o(p)
    assert g.node_ids == [9, 4000000000000] and g.num_nodes == 2
    assert (g.edges[0].i, g.edges[0].j) == (0, 1)


def test_size_limit(tmp_path):
    p = _write(tmp_path, V0 * 10, "big.g2o")
    with pytest.raises(ValueError, match="big.g2o.*limit"):
        read_g2o(p, max_bytes=100)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_g2o(tmp_path / "nope.g2o")


def test_cli_pgo(shared_dir, tmp_path, capsys):
    from lsw.cli import main
    out = tmp_path / "tiny_opt.g2o"
    rc = main(["pgo", str(shared_dir / "data/g2o/tinyGrid3D.g2o"), str(out), "--init", "chordal", "--fix", "0"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "theta convention" in text and "iterations" in text
    g = read_g2o(out)
    assert g.num_nodes == 9 and len(g.edges) == 11
    from lsw.slam.pgo.solver import pose_graph_objective
    assert pose_graph_objective(g) <= 18.616 * (1 + 1e-3)

    bad = _write(tmp_path, V0 + f"EDGE_SE3:QUAT 0 5 1 0 0 0 0 0 1 {INFO21}\n", "bad.g2o")
    rc = main(["pgo", str(bad), str(tmp_path / "o.g2o")])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and len(err.splitlines()) == 1 and "bad.g2o:2" in err
    assert not (tmp_path / "o.g2o").exists()
    rc = main(["pgo", str(shared_dir / "data/g2o/tinyGrid3D.g2o"), str(out), "--fix", "99"])
    assert rc == 1 and "--fix 99" in capsys.readouterr().err
