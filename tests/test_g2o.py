"""g2o reader/writer: formats, id mapping, untrusted-input errors, atomic writes, the `lsw pgo` command."""
from __future__ import annotations

import numpy as np
import pytest

from lsw.geometry import se3_exp
from lsw.slam.pgo.g2o import format_g2o, read_g2o, write_g2o
from lsw.slam.pgo.graph import Edge, PoseGraph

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
