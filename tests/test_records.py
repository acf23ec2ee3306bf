"""Per-frame records as columns (lsw.slam.records): exact round trips, the fallbacks, and a SLAM state that
pickles its records as a few arrays."""
import math
import pickle
from dataclasses import dataclass, fields

import numpy as np
import pytest

from lsw.slam import records
from lsw.slam.system import FrameResult


def _result(i: int, report=None) -> FrameResult:
    rng = np.random.default_rng(i)
    return FrameResult(index=1000 + i, timestamp=i * 0.0333333, c2w=rng.normal(size=(4, 4)), tracked=i % 7 != 3,
                       reinitialised=i == 5, is_keyframe=i % 4 == 0, new_submap=i == 0, submap_id=i // 10,
                       tracking_loss=float("nan") if i == 0 else 1.0 / (i + 3), tracking_iterations=3 * i,
                       tracking_s=0.1 / (i + 1), mapping_s=0.0, loop_s=0.0, n_gaussians=2 ** 40 + i,
                       loop_report=report)


def _same(a, b) -> None:
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        assert type(x) is type(y), f.name
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y) and x is not y
        elif isinstance(x, float) and math.isnan(x):
            assert math.isnan(y)
        else:
            assert x == y, f.name


def test_frame_results_round_trip_bit_for_bit():
    res = [_result(i, report={"submap": i} if i in (0, 10) else None) for i in range(25)]
    cols = records.to_columns(res)
    kinds = {k: kind for k, (kind, _) in cols["columns"].items()}
    assert kinds["c2w"] == "stack" and kinds["loop_report"] == "sparse"
    assert {kinds[k] for k in ("index", "timestamp", "tracked", "tracking_loss", "n_gaussians")} == {"array"}
    back = records.from_columns(FrameResult, pickle.loads(pickle.dumps(cols)))
    assert len(back) == len(res)
    for a, b in zip(res, back):
        _same(a, b)
    assert records.from_columns(FrameResult, records.to_columns([])) == []


@dataclass
class _Mixed:
    a: object
    b: object
    c: object


def test_columns_fall_back_to_lists_where_an_array_would_change_a_value():
    rows = [_Mixed(a=1, b=np.float32(0.5), c="x"), _Mixed(a=2.5, b=np.float32(1.5), c="y"),
            _Mixed(a=2 ** 70, b=np.float32(2.5), c=None)]
    cols = records.to_columns(rows)
    assert [cols["columns"][k][0] for k in "abc"] == ["list", "list", "sparse"]
    for x, y in zip(rows, records.from_columns(_Mixed, cols)):
        assert (type(x.a), x.a, type(x.b), x.b, x.c) == (type(y.a), y.a, type(y.b), y.b, y.c)
    big = [_Mixed(a=2 ** 63, b=True, c=1.0), _Mixed(a=1, b=False, c=2.0)]
    cols = records.to_columns(big)
    assert cols["columns"]["a"][0] == "list" and cols["columns"]["b"][0] == "array"
    assert [r.a for r in records.from_columns(_Mixed, cols)] == [2 ** 63, 1]


def test_bad_columns_are_a_value_error():
    cols = records.to_columns([_result(i) for i in range(3)])
    cols["columns"]["index"] = ("array", np.arange(2))
    with pytest.raises(ValueError, match="column 'index' has 2 values, expected 3"):
        records.from_columns(FrameResult, cols)
    cols["columns"]["index"] = ("sparse", {-1: 5})
    with pytest.raises(ValueError, match="row -1 of a sparse column outside 0..2"):
        records.from_columns(FrameResult, cols)
    cols["columns"]["index"] = ("code", None)
    with pytest.raises(ValueError, match="unknown column kind"):
        records.from_columns(FrameResult, cols)


def test_poses_stack_only_when_uniform():
    poses = [np.random.default_rng(i).normal(size=(4, 4)) for i in range(5)]
    st = records.stack_poses(poses)
    assert isinstance(st, np.ndarray) and st.shape == (5, 4, 4)
    back = records.unstack_poses(st)
    assert all(np.array_equal(a, b) and b.base is None for a, b in zip(poses, back))
    mixed = poses[:2] + [None]
    assert records.stack_poses(mixed) is mixed and records.unstack_poses(mixed) == mixed
    f32 = [p.astype(np.float32) for p in poses]
    assert records.stack_poses(f32) is f32
    assert records.stack_poses([]) == []


def test_slam_state_pickles_records_as_columns(tmp_path):
    """A SLAM's checkpointed state holds the per-frame records as columns and comes back equal."""
    from lsw.io.types import Intrinsics
    from lsw.config import load_config
    from lsw.slam.system import SLAM
    slam = SLAM(load_config("synthetic"), Intrinsics(width=16, height=12, fx=10.0, fy=10.0, cx=8.0, cy=6.0))
    slam.results = [_result(i) for i in range(12)]
    slam._local_c2w = [r.c2w.copy() for r in slam.results]
    slam._frame_submap = [r.submap_id for r in slam.results]
    state = slam.__getstate__()
    assert isinstance(state["results"], dict) and state["_local_c2w"].shape == (12, 4, 4)
    assert state["_frame_submap"].dtype == np.int64
    from lsw.slam.checkpoint import load_checkpoint, save_checkpoint
    back = load_checkpoint(save_checkpoint(slam, tmp_path / "ck.pkl"))
    for a, b in zip(slam.results, back.results):
        _same(a, b)
    assert all(np.array_equal(a, b) for a, b in zip(slam._local_c2w, back._local_c2w))
    assert back._frame_submap == slam._frame_submap and all(type(s) is int for s in back._frame_submap)
