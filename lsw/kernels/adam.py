"""Adam over Warp arrays (float32 scalars or float32 vectors: float, vec3, vec4, ...).

Each parameter group is one contiguous array with ``requires_grad``; it is handled as a flat
float32 view, so one kernel serves every dtype. The update is PyTorch's Adam (no weight decay):

    m ← β1 m + (1−β1) g;  v ← β2 v + (1−β2) g²
    p ← p − lr/(1−β1ᵗ) · m / (sqrt(v)/sqrt(1−β2ᵗ) + eps)

with t the group's step count. Step counts and learning rates live on the device, so ``step()``
launches the same kernels with the same arguments every time: no device→host copies, and a
sequence of ``step()`` calls can be captured in a CUDA graph (``wp.ScopedCapture``) and replayed;
``set_lr`` / ``reset`` / ``load_state_dict`` write into those device arrays and stay valid for a
captured graph, ``resize`` replaces buffers (capture again after it).
``step()`` reads ``array.grad`` and does not zero it; ``zero_grad()`` does.

Gaussians appended / pruned between mapping iterations: ``resize(i, new_array, keep)`` replaces
group i's array and carries its moments over — ``keep`` is an int array with one entry per row of
``new_array``: the row's index in the old array, or −1 for a new row (zero moments). With
``keep=None`` the first min(old, new) rows keep their moments (appending at the end); the step
count is kept either way (as PyTorch implementations that concatenate zero moments do).
Per-element learning rates (a flat float array such as ``pose_delta``) need a fixed length.
"""
from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def _adam_step(p: wp.array(dtype=float), g: wp.array(dtype=float), m: wp.array(dtype=float),
               v: wp.array(dtype=float), lr: wp.array(dtype=float), lr_per_elem: int,
               bias: wp.array(dtype=float), group: int, b1: float, b2: float, eps: float):
    i = wp.tid()
    bc1 = bias[2 * group]
    sqrt_bc2 = bias[2 * group + 1]
    gi = g[i]
    mi = b1 * m[i] + (1.0 - b1) * gi
    vi = b2 * v[i] + (1.0 - b2) * gi * gi
    m[i] = mi
    v[i] = vi
    rate = lr[0]
    if lr_per_elem != 0:
        rate = lr[i]
    p[i] = p[i] - (rate / bc1) * mi / (wp.sqrt(vi) / sqrt_bc2 + eps)


@wp.kernel
def _count_step(steps: wp.array(dtype=wp.int32), b1: wp.float64, b2: wp.float64,
                bias: wp.array(dtype=float)):
    """steps += 1; bias = (1 − β1ᵗ, sqrt(1 − β2ᵗ)) per group, in float64."""
    k = wp.tid()
    t = steps[k] + 1
    steps[k] = t
    tf = wp.float64(t)
    bias[2 * k] = float(wp.float64(1.0) - wp.pow(b1, tf))
    bias[2 * k + 1] = float(wp.sqrt(wp.float64(1.0) - wp.pow(b2, tf)))


@wp.kernel
def _gather_rows(src: wp.array(dtype=float), idx: wp.array(dtype=wp.int32), comps: int,
                 dst: wp.array(dtype=float)):
    t = wp.tid()
    row = t / comps
    c = t - row * comps
    k = idx[row]
    if k >= 0:
        dst[t] = src[k * comps + c]
    else:
        dst[t] = 0.0


def _flat(a: wp.array) -> wp.array:
    """A flat float32 view of a contiguous float32 (vector) array."""
    return wp.array(ptr=a.ptr, dtype=wp.float32, shape=(a.size * wp.types.type_size(a.dtype),),
                    device=a.device, copy=False)


class _Group:
    def __init__(self, index: int, array, lr):
        self.array = None
        self.set_array(index, array)
        self.m = wp.zeros(self.n, dtype=float, device=self.device)
        self.v = wp.zeros(self.n, dtype=float, device=self.device)
        self.lr_host = None
        self.lr_arr = None
        self.set_lr(index, lr)

    def set_array(self, index: int, array):
        if not isinstance(array, wp.array):
            raise ValueError(f"params[{index}]: expected a wp.array, got {type(array).__name__}")
        dt = array.dtype
        if not (dt == wp.float32 or (wp.types.type_is_vector(dt)
                                     and getattr(dt, "_wp_scalar_type_", None) == wp.float32)):
            raise ValueError(f"params[{index}]: dtype {wp.types.type_repr(dt)} is not "
                             "float32 or a float32 vector")
        if not array.is_contiguous:
            raise ValueError(f"params[{index}]: array must be contiguous")
        if not array.requires_grad or array.grad is None:
            raise ValueError(f"params[{index}]: array needs requires_grad=True")
        self.array = array
        self.device = array.device
        self.comps = wp.types.type_size(dt)
        self.rows = array.size
        self.n = self.rows * self.comps
        self._views = None

    def views(self):
        """(param view, grad view), rebuilt when the array's grad buffer has been replaced."""
        a = self.array
        if a.grad is None:
            raise ValueError("Adam.step: a parameter array has no .grad")
        key = (a.ptr, a.grad.ptr)
        if self._views is None or self._views[0] != key:
            self._views = (key, _flat(a), _flat(a.grad))
        return self._views[1], self._views[2]

    @property
    def per_elem(self) -> bool:
        return np.ndim(self.lr_host) == 1

    def set_lr(self, index: int, lr):
        lrs = np.asarray(lr, dtype=np.float64)
        if lrs.ndim == 0:
            lrs = lrs.reshape(1)
            per_elem = False
        else:
            lrs = lrs.ravel()
            per_elem = True
            if self.comps != 1 or lrs.size != self.n:
                raise ValueError(f"lr of group {index}: per-element learning rates need a flat float "
                                 f"array of {lrs.size} elements, the array has {self.n} values of "
                                 f"{wp.types.type_repr(self.array.dtype)}")
        if not np.all(np.isfinite(lrs)) or np.any(lrs < 0.0):
            raise ValueError(f"lr of group {index}: must be finite and >= 0, got {lr!r}")
        if self.lr_arr is not None and self.per_elem == per_elem and self.lr_arr.size == lrs.size:
            self.lr_arr.assign(lrs.astype(np.float32))   # in place: a captured graph stays valid
        else:
            self.lr_arr = wp.array(lrs.astype(np.float32), dtype=float, device=self.device)
        self.lr_host = lrs.copy() if per_elem else float(lrs[0])


class Adam:
    """Adam over a list of ``(wp.array, lr)`` groups; see the module docstring.

    params: [(array, lr), ...]; array: contiguous float32 / float32-vector array with
    ``requires_grad``, all on one device; lr: float, or a sequence of per-element rates for a
    flat float array (e.g. ``pose_delta``: [lt, lt, lt, lr, lr, lr]).
    """

    def __init__(self, params, betas=(0.9, 0.999), eps: float = 1e-15):
        try:
            b1, b2 = (float(b) for b in betas)
        except (TypeError, ValueError):
            raise ValueError(f"betas: expected two numbers, got {betas!r}") from None
        if not (0.0 <= b1 < 1.0 and 0.0 <= b2 < 1.0):
            raise ValueError(f"betas: must lie in [0, 1), got {betas!r}")
        eps = float(eps)
        if not np.isfinite(eps) or eps < 0.0:
            raise ValueError(f"eps: must be finite and >= 0, got {eps}")
        self.betas = (b1, b2)
        self.eps = eps
        self.groups: list[_Group] = []
        for i, item in enumerate(params):
            try:
                array, lr = item
            except (TypeError, ValueError):
                raise ValueError(f"params[{i}]: expected an (array, lr) pair") from None
            self.groups.append(_Group(i, array, lr))
        if not self.groups:
            raise ValueError("params: needs at least one (array, lr) group")
        self.device = self.groups[0].device
        for i, grp in enumerate(self.groups):
            if grp.device != self.device:
                raise ValueError(f"params[{i}]: on device {grp.device}, group 0 is on {self.device}")
        self._steps = wp.zeros(len(self.groups), dtype=wp.int32, device=self.device)
        self._bias = wp.ones(2 * len(self.groups), dtype=float, device=self.device)

    def __len__(self) -> int:
        return len(self.groups)

    def _group(self, i: int) -> _Group:
        if not isinstance(i, (int, np.integer)) or not 0 <= i < len(self.groups):
            raise ValueError(f"group_index: {i!r} is not in [0, {len(self.groups)})")
        return self.groups[i]

    def array(self, i: int):
        """The parameter array of group i."""
        return self._group(i).array

    def step(self):
        """One Adam step on every group (reads ``.grad``, keeps it); step counts += 1."""
        b1, b2 = self.betas
        wp.launch(_count_step, dim=len(self.groups), inputs=[self._steps, b1, b2, self._bias],
                  device=self.device, record_tape=False)
        for gi, grp in enumerate(self.groups):
            if grp.n == 0:
                continue
            p, g = grp.views()
            wp.launch(_adam_step, dim=grp.n,
                      inputs=[p, g, grp.m, grp.v, grp.lr_arr, int(grp.per_elem), self._bias, gi,
                              b1, b2, self.eps],
                      device=grp.device, record_tape=False)

    def zero_grad(self):
        """Zero ``.grad`` of every parameter array."""
        for grp in self.groups:
            if grp.array.grad is not None:
                grp.array.grad.zero_()

    def set_lr(self, group_index: int, lr):
        self._group(group_index).set_lr(group_index, lr)

    def get_lr(self, group_index: int):
        """float, or a float64 numpy array for per-element rates."""
        lr = self._group(group_index).lr_host
        return lr.copy() if isinstance(lr, np.ndarray) else lr

    def steps(self) -> np.ndarray:
        """Step count per group (int64; reads the device)."""
        return self._steps.numpy().astype(np.int64)

    def reset(self, group_index: int | None = None):
        """Zero the moments and the step count (of one group, or of all)."""
        idx = range(len(self.groups)) if group_index is None else [group_index]
        steps = self._steps.numpy()
        for i in idx:
            grp = self._group(i)
            grp.m.zero_()
            grp.v.zero_()
            steps[i] = 0
        self._steps.assign(steps)

    def resize(self, group_index: int, new_array, keep=None):
        """Replace group ``group_index``'s array by ``new_array`` (same dtype), keeping moments.

        keep: None (row r of the new array takes row r's moments for r < old rows, zeros after),
        or int array of length ``len(new_array)``: old row index per new row, −1 for new rows.
        The step count is kept.
        """
        grp = self._group(group_index)
        old_rows, comps, dtype = grp.rows, grp.comps, grp.array.dtype
        if not isinstance(new_array, wp.array) or new_array.dtype != dtype:
            raise ValueError(f"new_array: expected a wp.array of {wp.types.type_repr(dtype)}")
        if new_array.device != grp.device:
            raise ValueError(f"new_array: on device {new_array.device}, expected {grp.device}")
        if grp.per_elem and new_array.size != old_rows:
            raise ValueError("new_array: a group with per-element learning rates cannot change size")
        new_rows = new_array.size
        if keep is None:
            idx = np.arange(new_rows, dtype=np.int64)
            idx[idx >= old_rows] = -1
        else:
            idx = np.asarray(keep.numpy() if isinstance(keep, wp.array) else keep)
            if idx.ndim != 1 or idx.shape[0] != new_rows or not np.issubdtype(idx.dtype, np.integer):
                raise ValueError(f"keep: expected {new_rows} integer indices, got shape "
                                 f"{idx.shape} of {idx.dtype}")
            if idx.size and (idx.max() >= old_rows or idx.min() < -1):
                raise ValueError(f"keep: indices must lie in [-1, {old_rows})")
        old_m, old_v = grp.m, grp.v
        grp.set_array(group_index, new_array)
        grp.m = wp.zeros(grp.n, dtype=float, device=grp.device)
        grp.v = wp.zeros(grp.n, dtype=float, device=grp.device)
        if grp.n and old_rows:
            idx_wp = wp.array(idx.astype(np.int32), dtype=wp.int32, device=grp.device)
            for src, dst in ((old_m, grp.m), (old_v, grp.v)):
                wp.launch(_gather_rows, dim=grp.n, inputs=[src, idx_wp, comps], outputs=[dst],
                          device=grp.device, record_tape=False)

    # ------------------------------------------------------------------ checkpointing
    def state_dict(self) -> dict:
        """Everything needed to resume, as numpy arrays (``np.savez``-able, exact round trip).

        Keys: ``num_groups``, ``betas`` (2,), ``eps``, and per group i: ``step_i`` (int64),
        ``lr_i`` (float64 scalar or (n,) per-element), ``m_i`` / ``v_i`` (float32, the array's
        shape with vector components as a last axis).
        """
        d = {"num_groups": np.int64(len(self.groups)),
             "betas": np.asarray(self.betas, dtype=np.float64),
             "eps": np.float64(self.eps)}
        steps = self.steps()
        for i, grp in enumerate(self.groups):
            shape = tuple(grp.array.shape) + ((grp.comps,) if grp.comps > 1 else ())
            d[f"step_{i}"] = np.int64(steps[i])
            d[f"lr_{i}"] = np.array(grp.lr_host, dtype=np.float64)
            d[f"m_{i}"] = grp.m.numpy().reshape(shape).copy()
            d[f"v_{i}"] = grp.v.numpy().reshape(shape).copy()
        return d

    def load_state_dict(self, d: dict):
        """Restore moments, step counts, learning rates, betas and eps from ``state_dict()``."""
        for key in ("num_groups", "betas", "eps"):
            if key not in d:
                raise ValueError(f"state_dict: missing key {key!r}")
        if int(d["num_groups"]) != len(self.groups):
            raise ValueError(f"state_dict: has {int(d['num_groups'])} groups, optimiser has "
                             f"{len(self.groups)}")
        betas = np.asarray(d["betas"], dtype=np.float64)
        if betas.shape != (2,) or not (0.0 <= betas[0] < 1.0 and 0.0 <= betas[1] < 1.0):
            raise ValueError("state_dict: betas must be 2 numbers in [0, 1)")
        staged = []
        for i, grp in enumerate(self.groups):
            for key in (f"step_{i}", f"lr_{i}", f"m_{i}", f"v_{i}"):
                if key not in d:
                    raise ValueError(f"state_dict: missing key {key!r}")
            m = np.asarray(d[f"m_{i}"], dtype=np.float32).ravel()
            v = np.asarray(d[f"v_{i}"], dtype=np.float32).ravel()
            if m.size != grp.n or v.size != grp.n:
                raise ValueError(f"state_dict: m_{i}/v_{i} have {m.size}/{v.size} values, "
                                 f"group {i} has {grp.n}")
            step = int(d[f"step_{i}"])
            if not 0 <= step < 2 ** 31:
                raise ValueError(f"state_dict: step_{i} = {step} is out of range")
            staged.append((grp, m, v, step, d[f"lr_{i}"]))
        for i, (grp, _, _, _, lr) in enumerate(staged):
            grp.set_lr(i, lr)
        self.betas = (float(betas[0]), float(betas[1]))
        self.eps = float(d["eps"])
        for grp, m, v, _, _ in staged:
            grp.m.assign(m)
            grp.v.assign(v)
        self._steps.assign(np.array([s[3] for s in staged], dtype=np.int32))
