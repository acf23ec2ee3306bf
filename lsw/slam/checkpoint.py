"""Checkpoint and resume of a whole SLAM run: ``save_checkpoint(slam, path)`` / ``load_checkpoint(path)``.

What is saved: the ``SLAM`` object with everything it references — the config, every submap
(Gaussians on the device or on the host, keyframe ids/poses/images, descriptors, ``T_correction``),
the per-frame poses and ``FrameResult``s, the frame counter and previous frame, the tracker (running
loss level), the mapper (its ``numpy.random.Generator``, pickled with its ``bit_generator.state``), and
the loop closer (finished submaps — the same objects as ``slam.submaps`` —, place-recognizer database
and vocabulary, odometry and loop edges, tried pairs, reports, PGO count). Adam moments are not part of
the state: lsw creates a fresh optimiser per tracked frame and per keyframe mapping, so nothing of the
optimiser lives from one frame to the next. ``extra`` (a dict) carries what the caller needs to resume
(the CLI stores the dataset path, options, ground-truth poses seen so far and the next frame index).

How: one pickle, written by a ``pickle.Pickler`` whose ``reducer_override``
  - turns every ``wp.array`` into (host copy, dtype, requires_grad, grad copy, device) and rebuilds it on
    load, on the saved device or on ``load_checkpoint(..., device=)``; shared references stay shared;
  - turns a Warp ``Device`` into its alias (remapped the same way);
  - drops caches that hold kernels, launch objects and scratch buffers (``lsw.kernels.Renderer``,
    ``wp.Tape``, Warp kernels/modules): they load as ``None`` and their owners rebuild them lazily (the
    tracker and mapper create their ``Renderer`` on first use).
The caches carry no state that changes results: a fresh ``Renderer`` renders the same pixels as a warm
one (the test ``tests/test_checkpoint.py`` checks that a resumed run is bit-identical on CPU).

File format (version ``FORMAT_VERSION``): the line ``LSW-CHECKPOINT``, one JSON header line
(``format``, ``lsw_version``, ``frames``, ``payload_bytes``, ``payload_sha256``, ``created_utc``, ``device``,
``config``), then the pickle payload. ``load_checkpoint`` checks the magic, the format and lsw versions,
the payload length and its SHA-256 before it unpickles anything, so a truncated or foreign file is a
one-line ``ValueError``. Writes are atomic (temporary file in the same folder, fsync, ``os.replace``):
a crash or kill during a save leaves the previous checkpoint intact.

**Security**: a checkpoint is a Python pickle, and unpickling runs code chosen by whoever wrote the
file. Only load checkpoints you wrote yourself (the SHA-256 guards against truncation, not tampering).

Determinism. On CPU the pipeline is deterministic: every random choice is drawn from seeded numpy
Generators (mapping: ``run.seed``; loop detection/registration: ``loop.closure.seed``), set iteration is
over integers only, and Warp runs CPU kernels serially, so float atomics (``wp.atomic_add`` in the
rasterizer adjoints and the loss reductions) accumulate in a fixed order. Two CPU runs with the same
inputs and seed give bit-identical trajectories, and a run killed at frame k and resumed from its
checkpoint gives the same trajectory bit for bit (``tests/test_determinism.py``, ``tests/test_checkpoint.py``).
On CUDA the order in which threads' ``atomic_add``s land is not fixed: the per-Gaussian gradient
accumulation of the composite adjoint (many pixels adding into one Gaussian), the pose-gradient
reduction and the loss sums differ in their last bits from run to run. Those differences feed the Adam
steps and grow through tracking → mapping → the next frame, so two GPU runs are not bit-identical;
the size of the difference on the lead's GPU runs is recorded in the project report (measured by
running the same sequence twice with ``--device cuda:0`` and comparing ``trajectory.txt``), and a GPU run
resumed from a checkpoint is only as close to the uninterrupted run as two uninterrupted GPU runs are
to each other.
"""
from __future__ import annotations

import contextlib
import datetime
import hashlib
import io
import json
import logging
import pickle
import signal
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
MAGIC = b"LSW-CHECKPOINT\n"
CHECKPOINT_NAME = "checkpoint.pkl"
_MAX_HEADER = 64 * 1024

_load_state = threading.local()   # .device: the device arrays are rebuilt on during a load (or None)


def _lsw_version() -> str:
    import lsw
    return str(lsw.__version__)


# --------------------------------------------------------------------------------- pickling
def _cache_types() -> tuple:
    """Types dropped from a checkpoint (loaded as None, rebuilt lazily by their owners)."""
    types = [wp.Tape, wp.Kernel]
    mod = sys.modules.get("lsw.kernels.render")     # only if it was imported: no compile for a save
    if mod is not None and hasattr(mod, "Renderer"):
        types.append(mod.Renderer)
    if hasattr(wp, "Module"):
        types.append(wp.Module)
    return tuple(types)


def _dropped_cache():
    """Stands in for a dropped cache object (Renderer, Tape, kernel): loads as None."""
    return None


def _rebuild_device(alias: str):
    target = getattr(_load_state, "device", None)
    return wp.get_device(target if target is not None else alias)


def _rebuild_array(data: np.ndarray, dtype, shape: tuple, requires_grad: bool, grad, alias: str):
    target = getattr(_load_state, "device", None)
    device = target if target is not None else alias
    try:
        dev = wp.get_device(device)
    except Exception as exc:  # e.g. a checkpoint written on cuda:0 opened on a machine without a GPU
        raise ValueError(f"array saved on device {alias!r} cannot be restored on {device!r} ({exc}); "
                         f"pass device='cpu' (lsw run --resume ... --device cpu)") from None
    a = wp.array(data, dtype=dtype, device=dev, requires_grad=requires_grad)
    if tuple(a.shape) != tuple(shape):
        a = a.reshape(tuple(shape))
    if grad is not None and a.grad is not None:
        a.grad.assign(wp.array(grad, dtype=dtype, device=dev).reshape(tuple(shape)))
    return a


class _CheckpointPickler(pickle.Pickler):
    def __init__(self, file):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self._caches = _cache_types()

    def reducer_override(self, obj):
        if isinstance(obj, wp.array):
            data = np.ascontiguousarray(obj.numpy())
            grad = None
            if obj.requires_grad and obj.grad is not None:
                grad = np.ascontiguousarray(obj.grad.numpy())
            return _rebuild_array, (data, obj.dtype, tuple(obj.shape), bool(obj.requires_grad), grad,
                                    str(obj.device))
        if isinstance(obj, type):  # classes pickle by reference (never an instance check on a class)
            return NotImplemented
        if isinstance(obj, self._caches):
            return _dropped_cache, ()
        if isinstance(obj, wp.Device):
            return _rebuild_device, (str(obj.alias),)
        return NotImplemented


# --------------------------------------------------------------------------------- the file
@dataclass
class Checkpoint:
    """A loaded checkpoint: the SLAM object, the caller's ``extra`` dict, and the header."""
    slam: object
    extra: dict = field(default_factory=dict)
    header: dict = field(default_factory=dict)


def save_checkpoint(slam, path, extra: dict | None = None) -> Path:
    """Write the full state of ``slam`` (an ``lsw.slam.system.SLAM``) and ``extra`` (a picklable dict)
    to ``path`` atomically. Returns the Path. The state is only read (host copies of device arrays),
    so a save between two frames does not change the run. Raises ValueError if something in the
    state cannot be pickled (naming its type)."""
    from lsw.io.atomic import atomic_open

    path = Path(path)
    buf = io.BytesIO()
    try:
        _CheckpointPickler(buf).dump({"slam": slam, "extra": dict(extra or {})})
    except (pickle.PicklingError, TypeError, AttributeError) as exc:
        raise ValueError(f"checkpoint {path}: the SLAM state cannot be saved ({exc})") from None
    payload = buf.getvalue()
    header = {
        "format": FORMAT_VERSION,
        "lsw_version": _lsw_version(),
        "frames": int(getattr(slam, "_n_frames", len(getattr(slam, "results", [])))),
        "submaps": len(getattr(slam, "submaps", [])),
        "device": str(getattr(slam, "device", "")),
        "config": str(getattr(getattr(slam, "cfg", None), "name", "")),
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "payload_bytes": len(payload),
        "payload_sha256": hashlib.sha256(payload).hexdigest(),
    }
    with atomic_open(path, "wb") as f:
        f.write(MAGIC)
        f.write(json.dumps(header, sort_keys=True).encode("utf-8") + b"\n")
        f.write(payload)
    return path


def _read(path) -> tuple[dict, bytes]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path}: no such file")
    with open(path, "rb") as f:
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            raise ValueError(f"checkpoint {path}: not an lsw checkpoint (bad magic)")
        line = f.readline(_MAX_HEADER)
        try:
            header = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError):
            raise ValueError(f"checkpoint {path}: corrupt header") from None
        if not isinstance(header, dict):
            raise ValueError(f"checkpoint {path}: corrupt header")
        fmt = header.get("format")
        if fmt != FORMAT_VERSION:
            raise ValueError(f"checkpoint {path}: format version {fmt!r}, this lsw reads version {FORMAT_VERSION}")
        ver = header.get("lsw_version")
        if ver != _lsw_version():
            raise ValueError(f"checkpoint {path}: written by lsw {ver}, this is lsw {_lsw_version()} "
                             f"(checkpoints are only read by the version that wrote them)")
        n = header.get("payload_bytes")
        if not isinstance(n, int) or n < 0:
            raise ValueError(f"checkpoint {path}: corrupt header (payload_bytes)")
        payload = f.read(n + 1)
    if len(payload) != n:
        raise ValueError(f"checkpoint {path}: truncated or padded (payload {len(payload)} bytes, header says {n})")
    if hashlib.sha256(payload).hexdigest() != header.get("payload_sha256"):
        raise ValueError(f"checkpoint {path}: payload checksum mismatch (corrupt file)")
    return header, payload


def checkpoint_info(path) -> dict:
    """The header of a checkpoint (frames, submaps, device, config, versions) without unpickling it.
    Raises FileNotFoundError / ValueError like :func:`load_checkpoint`."""
    return _read(path)[0]


def read_checkpoint(path, device=None) -> Checkpoint:
    """Load a checkpoint written by :func:`save_checkpoint`: the SLAM object (arrays on ``device``,
    default the device it was saved on), its ``extra`` dict and its header.

    Only load checkpoints you wrote yourself: this unpickles the file (see the module docstring)."""
    header, payload = _read(path)
    _load_state.device = str(wp.get_device(device)) if device is not None else None
    try:
        data = pickle.loads(payload)
    except ValueError as exc:
        raise ValueError(f"checkpoint {path}: {exc}") from None
    except Exception as exc:  # a class that moved/renamed since, ...
        raise ValueError(f"checkpoint {path}: cannot be restored ({type(exc).__name__}: {exc})") from None
    finally:
        _load_state.device = None
    if not isinstance(data, dict) or "slam" not in data:
        raise ValueError(f"checkpoint {path}: unexpected payload")
    slam = data["slam"]
    if device is not None:
        _retarget(slam, str(wp.get_device(device)))
    return Checkpoint(slam=slam, extra=data.get("extra") or {}, header=header)


def load_checkpoint(path, device=None):
    """The ``SLAM`` saved in ``path`` (see :func:`read_checkpoint`; only load checkpoints you wrote)."""
    return read_checkpoint(path, device=device).slam


def _retarget(slam, device: str) -> None:
    """Point the device strings of the SLAM parts at ``device`` (arrays were rebuilt there)."""
    for obj in (slam, getattr(slam, "tracker", None), getattr(slam, "mapper", None),
                getattr(slam, "loop_closer", None)):
        if obj is not None and hasattr(obj, "device"):
            obj.device = device


# --------------------------------------------------------------------------------- run helpers
def frames_from(dataset, start: int = 0):
    """Iterate the frames of ``dataset`` whose position is >= ``start`` (positions 0..len-1), with the
    dataset's own skipping and logging of bad frames; positions before ``start`` are not decoded."""
    if start <= 0:
        yield from dataset
        return
    iterate = getattr(dataset, "_iterate", None)
    if iterate is None:  # a plain iterable of Frames
        for frame in dataset:
            if frame.index >= start:
                yield frame
        return
    skipped = object()
    for frame in iterate(lambda i: skipped if i < start else dataset[i]):
        if frame is not skipped:
            yield frame


class InterruptGuard:
    """Defer Ctrl-C (SIGINT) to a safe point: inside the ``with`` block the first SIGINT only sets
    ``requested`` (the loop checks it between frames, saves and stops); a second one raises
    KeyboardInterrupt at once. Outside the main thread (where signals cannot be caught) it does nothing."""

    def __init__(self):
        self.requested = False
        self._old = None

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True
        log.warning("interrupt: finishing the current frame, then saving the state (Ctrl-C again to abort)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            with contextlib.suppress(ValueError, OSError):
                self._old = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None
        return False


class RunInterrupted(Exception):
    """A run stopped on Ctrl-C after saving its state (``checkpoint``: the file, or None)."""

    def __init__(self, checkpoint, frames: int):
        self.checkpoint = checkpoint
        self.frames = frames
        where = f"state saved to {checkpoint}" if checkpoint else "no output folder, state not saved"
        super().__init__(f"interrupted after {frames} frames; {where}")
