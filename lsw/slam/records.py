"""Per-frame records as columns, for checkpoints: N records of one dataclass (``FrameResult``) ↔ one column
per field; N poses ((4,4) float64 arrays) ↔ one (N,4,4) array.

    cols = to_columns(slam.results)            # {"n": N, "columns": {field: (kind, payload)}}
    results = from_columns(FrameResult, cols)  # equal records, field by field, bit for bit
    stored = stack_poses(poses)                # (N,4,4) float64 array, or the list as it was
    poses = unstack_poses(stored)              # a list again (copies of the rows)

Why: a checkpoint pickles the whole run every ``--checkpoint-every`` frames. Pickled one by one, the
per-frame records (each frame's FrameResult with its pose, the submap-local pose and the ground-truth
pose: some twenty Python objects a frame) make every save create short-lived objects in proportion to the
frames so far. Interleaved with the records the next frames add, they leave CPython's small-object
arenas pinned, and the resident memory of a long run grows beyond what it holds (issue 13's long run).
As columns a save pickles a handful of arrays however long the run is, and the file is smaller.

Values round-trip exactly. A field becomes a bool / int64 / float64 array only when every value is of
exactly that Python type (``bool``, ``int`` within int64, ``float``), and comes back as those Python
values; a field of equal-shape NumPy arrays is stacked and comes back as copies of the rows (same dtype);
a field that is mostly None (``loop_report``) is kept as {row: value}; anything else stays a list.
"""
from __future__ import annotations

import dataclasses

import numpy as np

_SCALARS = ((bool, np.bool_), (int, np.int64), (float, np.float64))


def _column(values: list) -> tuple:
    """(kind, payload) of one field's values: see the module doc."""
    kinds = {type(v) for v in values}
    for py, dt in _SCALARS:
        if kinds == {py}:
            try:
                return "array", np.array(values, dtype=dt)
            except OverflowError:       # an int beyond int64
                return "list", list(values)
    if kinds == {np.ndarray}:
        first = values[0]
        if all(v.shape == first.shape and v.dtype == first.dtype for v in values) and first.dtype != object:
            return "stack", np.stack(values)
    if type(None) in kinds:
        return "sparse", {i: v for i, v in enumerate(values) if v is not None}
    return "list", list(values)


def _values(kind: str, payload, n: int) -> list:
    if kind == "array":
        return payload.tolist()
    if kind == "stack":
        return [np.array(row) for row in payload]
    if kind == "sparse":
        out = [None] * n
        for i, v in payload.items():
            if not 0 <= int(i) < n:
                raise ValueError(f"per-frame records: row {i} of a sparse column outside 0..{n - 1}")
            out[int(i)] = v
        return out
    if kind == "list":
        return list(payload)
    raise ValueError(f"per-frame records: unknown column kind {kind!r}")


def to_columns(records: list) -> dict:
    """{"n": N, "columns": {field name: (kind, payload)}} of ``records`` (instances of one dataclass)."""
    if not records:
        return {"n": 0, "columns": {}}
    names = [f.name for f in dataclasses.fields(records[0])]
    return {"n": len(records), "columns": {k: _column([getattr(r, k) for r in records]) for k in names}}


def from_columns(cls, cols: dict) -> list:
    """The list of ``cls`` records that ``to_columns`` made ``cols`` from."""
    n = int(cols["n"])
    fields = {k: _values(kind, payload, n) for k, (kind, payload) in cols["columns"].items()}
    for k, v in fields.items():
        if len(v) != n:
            raise ValueError(f"per-frame records: column {k!r} has {len(v)} values, expected {n}")
    return [cls(**{k: v[i] for k, v in fields.items()}) for i in range(n)]


def stack_poses(poses: list):
    """(N,4,4) float64 array of ``poses`` when every one is a (4,4) float64 array; else the list itself."""
    if poses and all(isinstance(p, np.ndarray) and p.shape == (4, 4) and p.dtype == np.float64 for p in poses):
        return np.stack(poses)
    return poses


def unstack_poses(stored) -> list:
    """A list of poses from what ``stack_poses`` returned (copies of the rows of an array)."""
    if isinstance(stored, np.ndarray):
        return [np.array(p) for p in stored]
    return list(stored)
