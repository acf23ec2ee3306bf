"""Deterministic (order-independent) reductions for CUDA runs: ``run.deterministic`` (lsw.config.RunConfig).

On CUDA the order in which float ``wp.atomic_add``s to one address land changes from run to run, and float
addition is not associative, so sums built from atomics differ in their last bits. With the switch on
(``set_deterministic(True)``; ``lsw.slam.system.SLAM`` sets it from ``run.deterministic``) the kernels that
reduce many threads into one value use, instead of float atomics:

  * **split fixed point** where many threads add into many addresses (the composite adjoint's per-Gaussian
    gradients, ``composite_staged.py``; the loss and SSIM sums, ``losses.py`` / ``ssim.py``): a float32
    contribution x is split exactly into hi = floor(x·2²⁰) and lo = (x·2²⁰ − hi)·2⁴⁰ (truncated), two int64
    words added with integer atomics. Integer addition is associative, so the sum is the same whatever the
    order; the value is hi·2⁻²⁰ + lo·2⁻⁶⁰ (float64, then float32). Range |sum| < 2⁴³ (≈ 8.8e12), resolution
    2⁻⁶⁰ (≈ 8.7e-19): every contribution ≥ 2⁻³⁶ (≈ 1.5e-11) is added exactly (then the sum rounded
    once to float32, closer than a float32 atomic sum); smaller ones lose the bits below 2⁻⁶⁰. Up to 2²³
    contributions per address (lo words stay below 2⁶³). A non-finite contribution sets the array's
    flag word and every value read back from that array is NaN (so does one of magnitude ≥ 2⁴²).
  * **ordered partial sums** where a fixed set of threads reduce into a few values (the pose gradient,
    ``project.pose_reduce_kernel``; the exposure gradient, ``exposure.py``): each thread writes its partial
    sum to its own slot, and a second kernel adds the slots in thread order (as ``dense_align`` always does).
    On the CPU (one thread per launch, atomics land in thread order) these give the same bits as the atomics.

On the CPU Warp runs every launch on one thread, so float atomics land in a fixed order and runs are
deterministic with the switch off: the switch leaves CPU launches as they are (``set_deterministic(True,
on_cpu=True)`` runs the deterministic kernels there too; tests/test_determinism.py compares both paths).
"""
from __future__ import annotations

import os

import warp as wp

_STATE = {"on": False, "on_cpu": False}

HI_SCALE = 1048576.0            # 2^20
LO_SCALE = 1099511627776.0      # 2^40 (lo unit: 2^-60 of the value)


def set_deterministic(on: bool, on_cpu: bool | None = None) -> None:
    """Turn the order-independent reductions on or off for this process (every kernel launched after).
    They apply to CUDA launches only (CPU launches are deterministic already) unless ``on_cpu`` (tests and
    benchmarks: the same kernels run on the CPU; None: the environment variable ``LSW_DETERMINISTIC_ON_CPU=1``)."""
    if on_cpu is None:
        on_cpu = os.environ.get("LSW_DETERMINISTIC_ON_CPU", "") == "1"
    _STATE["on"] = bool(on)
    _STATE["on_cpu"] = bool(on) and bool(on_cpu)


def deterministic(device=None) -> bool:
    """True when the order-independent reductions are on for launches on ``device`` (see the module doc)."""
    if not _STATE["on"]:
        return False
    if _STATE["on_cpu"] or device is None:
        return True
    if isinstance(device, str):
        return not device.startswith("cpu")
    return not wp.get_device(device).is_cpu


@wp.func
def fixed_add(acc: wp.array(dtype=wp.int64), slot: int, flag: int, x: float):
    """Add float x into slot ``slot`` (words 2·slot, 2·slot + 1) of a split fixed-point array; a non-finite x
    (or one beyond the range, |x| ≥ 2⁴²) sets word ``flag`` instead."""
    if wp.isfinite(x) and wp.abs(x) < 4.0e12:
        xd = wp.float64(x) * wp.float64(HI_SCALE)
        hi = wp.floor(xd)
        lo = (xd - hi) * wp.float64(LO_SCALE)
        wp.atomic_add(acc, 2 * slot, wp.int64(hi))
        wp.atomic_add(acc, 2 * slot + 1, wp.int64(lo))
    else:
        wp.atomic_add(acc, flag, wp.int64(1))


@wp.func
def fixed_value(acc: wp.array(dtype=wp.int64), slot: int, flag: int):
    """The float32 value of slot ``slot`` (NaN when the array's flag word is set)."""
    if acc[flag] != wp.int64(0):
        return wp.nan
    v = wp.float64(acc[2 * slot]) / wp.float64(HI_SCALE) + \
        wp.float64(acc[2 * slot + 1]) / (wp.float64(HI_SCALE) * wp.float64(LO_SCALE))
    return wp.float32(v)


@wp.kernel(enable_backward=False)
def fixed_to_scalar_kernel(acc: wp.array(dtype=wp.int64), flag: int, out: wp.array(dtype=float)):
    """out[k] += value of slot k, then slot k cleared (one thread per slot; the flag is cleared separately)."""
    k = wp.tid()
    out[k] = out[k] + fixed_value(acc, k, flag)
    acc[2 * k] = wp.int64(0)
    acc[2 * k + 1] = wp.int64(0)


@wp.kernel(enable_backward=False)
def clear_flag_kernel(acc: wp.array(dtype=wp.int64), flag: int):
    acc[flag] = wp.int64(0)


@wp.kernel(enable_backward=False)
def ordered_sum_kernel(partials: wp.array(dtype=float), n_parts: int, n_out: int, out: wp.array(dtype=float)):
    """out[k] += partials[0·n_out + k] + partials[1·n_out + k] + ... in part order (one thread per k; the
    additions run in the order the CPU atomics would)."""
    k = wp.tid()
    acc = out[k]
    for p in range(n_parts):
        acc += partials[p * n_out + k]
    out[k] = acc


def fixed_scratch(owner: wp.array, slots: int, attr: str = "_lsw_fixed") -> wp.array:
    """A zeroed split fixed-point array of ``slots`` slots (+ the flag word, index 2·slots) kept on ``owner``
    (reused by later calls, so it is capturable once allocated; grows when more slots are needed)."""
    acc = getattr(owner, attr, None)
    if acc is None or acc.shape[0] < 2 * slots + 1:
        acc = wp.zeros(2 * slots + 1, dtype=wp.int64, device=owner.device)
        setattr(owner, attr, acc)
    return acc


def add_fixed_scalar(acc: wp.array, out: wp.array) -> None:
    """out[0] += slot 0 of ``acc`` (a ``fixed_scratch`` of one slot); clears ``acc``."""
    wp.launch(fixed_to_scalar_kernel, dim=1, inputs=[acc, 2], outputs=[out], device=out.device, record_tape=False)
    wp.launch(clear_flag_kernel, dim=1, inputs=[acc, 2], device=out.device, record_tape=False)


def scalar_sink(out: wp.array) -> tuple:
    """(det flag, fixed-point scratch) for a loss kernel adding into ``out[0]``: (0, a dummy) with the switch
    off, (1, the out array's one-slot scratch) with it on; call ``finish_scalar`` after the launch."""
    if not deterministic(out.device):
        return 0, _dummy(out.device)
    return 1, fixed_scratch(out, 1)


def finish_scalar(det: int, acc: wp.array, out: wp.array) -> None:
    """After a loss kernel launched with ``scalar_sink``'s pair: move the fixed-point sum into out[0]."""
    if det:
        add_fixed_scalar(acc, out)


@wp.func
def add_scalar(out: wp.array(dtype=float), det: int, acc: wp.array(dtype=wp.int64), x: float):
    """out[0] += x: a float atomic (det == 0) or slot 0 of the split fixed-point ``acc`` (det != 0)."""
    if det != 0:
        fixed_add(acc, 0, 2, x)
    else:
        wp.atomic_add(out, 0, x)


_DUMMIES: dict = {}


def _dummy(device) -> wp.array:
    key = str(device)
    if key not in _DUMMIES:
        _DUMMIES[key] = wp.zeros(3, dtype=wp.int64, device=device)
    return _DUMMIES[key]
