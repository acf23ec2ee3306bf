"""Checkpoint and resume of a whole SLAM run: ``save_checkpoint(slam, path)`` / ``load_checkpoint(path)``.

What is saved: the ``SLAM`` object with everything it references — the config, every submap (Gaussians on
the device or on the host, keyframe ids/poses/images, descriptors, ``T_correction``), the per-frame poses
and ``FrameResult``s (as columns: ``lsw.slam.records``), the frame counter and previous frame, the tracker
(running loss level), the mapper (its ``numpy.random.Generator``, pickled with its ``bit_generator.state``),
and the loop closer (finished submaps — the same objects as ``slam.submaps`` —, place-recognizer database
and vocabulary, odometry and loop edges, tried pairs, reports, PGO count). No Adam moments carry from one
frame to the next (the mapper makes a fresh optimiser per keyframe; the tracker resets its step's optimiser
per frame and drops its device buffers when pickled), so none need saving. ``extra`` (a dict) carries what
the caller needs to resume (the CLI stores the dataset path, options, ground-truth poses seen so far and the
next frame index).

How: one pickle, written by a ``pickle.Pickler`` whose ``reducer_override``
  - turns every ``wp.array`` into (host copy, dtype, requires_grad, grad copy, device) and rebuilds it on
    load, on the saved device or on ``load_checkpoint(..., device=)``; shared references stay shared;
  - turns a Warp ``Device`` into its alias (remapped the same way);
  - drops caches that hold kernels, launch objects and scratch buffers (``lsw.kernels.Renderer``,
    ``wp.Tape``, captured ``wp.Graph``s, recorded launches, Warp kernels/modules): they load as ``None`` and
    their owners rebuild them lazily (the tracker and mapper create their ``Renderer`` on first use; the
    tracker's ``__getstate__`` also drops its fixed-capacity buffers and CUDA graph).
The caches carry no state that changes results: a fresh ``Renderer`` renders the same pixels as a warm
one (the test ``tests/test_checkpoint.py`` checks that a resumed run is bit-identical on CPU).

File format (version ``FORMAT_VERSION``): the line ``LSW-CHECKPOINT``, one JSON header line
(``format``, ``lsw_version``, ``frames``, ``payload_bytes``, ``payload_sha256``, ``created_utc``, ``device``,
``config``), then the pickle payload. ``load_checkpoint`` checks the magic, the format and lsw versions,
the payload length and its SHA-256 before it unpickles anything, so a truncated or foreign file is a
one-line ``ValueError``. Writes are atomic (temporary file in the same folder, fsync, ``os.replace``):
a crash or kill during a save leaves the previous checkpoint intact.

**Security**: a checkpoint is data, not code. The payload is read by a restricted unpickler
(``lsw.slam.checkpoint_unpickler.StateUnpickler``) that resolves only the (module, name) pairs in an explicit allow-list: the lsw
state classes (``SLAM``, submaps, tracker, mapper, loop closer and their records, the config dataclasses),
this module's array/device rebuilders, the two default loop-closure functions, NumPy's array, dtype and
random-generator reconstructors and Warp's scalar/vector/matrix types. Anything else — ``builtins.eval`` /
``exec`` / ``getattr``, ``os.system``, ``subprocess``, dotted names, any other module — is refused with a
one-line ``ValueError`` before it is even imported, so a crafted ``__reduce__`` never runs. The magic,
versions, length and SHA-256 of the payload are checked before any byte is unpickled (the SHA-256 guards
against truncation and corruption; it is not a signature: the restriction is what makes a stranger's file
safe to open).

Determinism. On CPU the pipeline is deterministic: every random choice is drawn from seeded numpy
Generators (mapping: ``run.seed``; loop detection/registration: ``loop.closure.seed``), set iteration is
over integers only, and Warp runs CPU kernels serially, so float atomics (``wp.atomic_add`` in the
rasterizer adjoints and the loss reductions) accumulate in a fixed order. Two CPU runs with the same
inputs and seed give bit-identical trajectories, and a run killed at frame k and resumed from its
checkpoint gives the same trajectory bit for bit (``tests/test_determinism.py``, ``tests/test_checkpoint.py``).
On CUDA, float ``wp.atomic_add``s (composite adjoints, pose / exposure gradients, loss and SSIM sums)
land in no fixed order, so two GPU runs differ in their last bits and the differences grow through
tracking and mapping (measured: up to 3.7 mm on a small scene, ``bench_results/determinism_h200.json``);
``run.deterministic: true`` replaces them with order-independent reductions (``lsw.kernels.deterministic``)
and makes repeated CUDA runs, and so a resumed one, bit-identical to each other.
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

from lsw.slam.checkpoint_unpickler import StateUnpickler, check_stream
from lsw.slam.records import stack_poses

log = logging.getLogger(__name__)

FORMAT_VERSION = 2        # 2: per-frame records as columns (lsw.slam.records)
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
    for name in ("Graph", "Launch", "ScopedCapture"):   # captured CUDA graphs, recorded launches
        if isinstance(getattr(wp, name, None), type):
            types.append(getattr(wp, name))
    mod = sys.modules.get("lsw.kernels.rasterize")     # only if it was imported: no compile for a save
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
        if isinstance(obj, np.ndarray) and type(obj) is np.ndarray and obj.dtype != object \
                and not (obj.flags.c_contiguous or obj.flags.f_contiguous):
            # as a contiguous copy: pickled through numpy's _frombuffer (sized by the bytes in the file), the
            # only array reconstructor the restricted unpickler allows
            return np.ascontiguousarray(obj).__reduce_ex__(pickle.HIGHEST_PROTOCOL)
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


_HEADER_RESERVE = 4096     # bytes of the header line a save reserves (JSON padded with blanks, then "\n")


def save_checkpoint(slam, path, extra: dict | None = None) -> Path:
    """Write the full state of ``slam`` (an ``lsw.slam.system.SLAM``) and ``extra`` (a picklable dict)
    to ``path`` atomically. Returns the Path. The state is only read (host copies of device arrays),
    so a save between two frames does not change the run. Raises ValueError if something in the
    state cannot be pickled (naming its type)."""
    from lsw.io.atomic import HashingWriter, atomic_open

    path = Path(path)
    with atomic_open(path, "wb") as f:
        # the header (payload size and hash) precedes the payload: reserve its line, stream the pickle
        # straight into the file (hashed on the way; no in-memory copy of the state, which glibc would keep
        # in the heap after the first large saves), then fill the line in
        f.write(MAGIC)
        header_at = f.tell()
        f.write(b" " * (_HEADER_RESERVE - 1) + b"\n")
        out = HashingWriter(f)
        try:
            _CheckpointPickler(out).dump({"slam": slam, "extra": dict(extra or {})})
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            raise ValueError(f"checkpoint {path}: the SLAM state cannot be saved ({exc})") from None
        header = {
            "format": FORMAT_VERSION,
            "lsw_version": _lsw_version(),
            "frames": int(getattr(slam, "_n_frames", len(getattr(slam, "results", [])))),
            "submaps": len(getattr(slam, "submaps", [])),
            "device": str(getattr(slam, "device", "")),
            "config": str(getattr(getattr(slam, "cfg", None), "name", "")),
            "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "payload_bytes": out.size,
            "payload_sha256": out.sha256.hexdigest(),
        }
        line = json.dumps(header, sort_keys=True).encode("utf-8")
        if len(line) >= _HEADER_RESERVE:
            raise ValueError(f"checkpoint {path}: header of {len(line)} bytes does not fit its {_HEADER_RESERVE}")
        f.seek(header_at)
        f.write(line.ljust(_HEADER_RESERVE - 1) + b"\n")   # JSON allows the trailing blanks
        f.seek(0, io.SEEK_END)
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
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ValueError(f"checkpoint {path}: corrupt header (payload_bytes)")
        have = path.stat().st_size - f.tell()
        if have != n:       # checked before reading: a declared size never decides an allocation
            raise ValueError(f"checkpoint {path}: truncated or padded (payload {have} bytes, header says {n})")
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

    The payload is read by the restricted unpickler (see the module doc's Security paragraph): a file
    that names any global outside the allow-list is refused with a ValueError before it runs."""
    header, payload = _read(path)
    check_stream(payload, path)     # declared lengths against the bytes there, before any allocation
    _load_state.device = str(wp.get_device(device)) if device is not None else None
    try:
        data = StateUnpickler(io.BytesIO(payload), path).load()
    except ValueError as exc:
        text = (str(exc).splitlines() or [""])[0][:300]
        raise ValueError(text if text.startswith("checkpoint ") else f"checkpoint {path}: {text}") from None
    except Exception as exc:  # a class that moved/renamed since, a corrupt pickle stream, ...
        first = (str(exc).splitlines() or [""])[0][:200]
        raise ValueError(f"checkpoint {path}: cannot be restored ({type(exc).__name__}: {first})") from None
    finally:
        _load_state.device = None
    slam_type = type(data.get("slam")) if isinstance(data, dict) else None
    if (getattr(slam_type, "__module__", None), getattr(slam_type, "__qualname__", None)) != ("lsw.slam.system", "SLAM") \
            or not isinstance(data.get("extra", {}), dict):
        raise ValueError(f"checkpoint {path}: unexpected payload (not the state of an lsw SLAM run)")
    slam = data["slam"]
    if device is not None:
        _retarget(slam, str(wp.get_device(device)))
    return Checkpoint(slam=slam, extra=data.get("extra") or {}, header=header)


def load_checkpoint(path, device=None):
    """The ``SLAM`` saved in ``path`` (see :func:`read_checkpoint`)."""
    return read_checkpoint(path, device=device).slam


def _retarget(slam, device: str) -> None:
    """Point the device attributes of the SLAM parts at ``device`` (arrays were rebuilt there; Warp
    ``Device`` objects were remapped by the unpickler), keeping each attribute's type (str or Device)."""
    for obj in (slam, getattr(slam, "tracker", None), getattr(slam, "mapper", None),
                getattr(slam, "loop_closer", None)):
        if obj is not None and hasattr(obj, "device"):
            obj.device = wp.get_device(device) if isinstance(obj.device, wp.Device) else device
    tracker = getattr(slam, "tracker", None)
    if getattr(tracker, "mode", None) == "graph" and not wp.get_device(device).is_cuda:
        tracker.mode = "eager"          # CUDA-graph tracking saved on a GPU, resumed on the CPU


class RunInterrupted(KeyboardInterrupt):
    """A run stopped on Ctrl-C / SIGTERM after the current frame, with its state saved to ``checkpoint`` (a
    Path, or None without an output folder) and the partial outputs written; ``exit_code`` is 128 + the
    signal number (130 for Ctrl-C). A KeyboardInterrupt, so any caller that handles Ctrl-C (the ``lsw``
    dispatcher: exit code 130) handles it."""

    def __init__(self, checkpoint, frames: int, signum: int | None = None):
        self.checkpoint = checkpoint
        self.frames = frames
        self.exit_code = 128 + int(signum if signum is not None else signal.SIGINT)
        where = f"state saved to {checkpoint}" if checkpoint else "no output folder, state not saved"
        super().__init__(f"interrupted after {frames} frames; {where}")


class RunCheckpointer:
    """Checkpoints of a CLI run in ``out/checkpoint.pkl``: every ``every`` processed frames (0 = only
    on interrupt) and when asked to stop. ``run_info`` (dataset path, options) is stored with each, so
    ``lsw run --resume OUT`` can reopen the dataset. ``remove()`` deletes the file after a finished run."""

    def __init__(self, out, every: int, run_info: dict | None = None):
        if isinstance(every, bool) or not isinstance(every, int) or every < 0:
            raise ValueError(f"--checkpoint-every must be an integer >= 0, got {every!r}")
        self.path = Path(out) / CHECKPOINT_NAME
        self.every = every
        self.run_info = dict(run_info or {})
        self.saved_frames = None

    def after_frame(self, slam, frame_index: int, gts: list, wall_s: float, stop: bool = False) -> bool:
        """Save if ``every`` frames have passed or ``stop``; ``frame_index`` is the dataset position of
        the frame just processed. Returns True if it saved."""
        n = len(slam.results)
        if not stop and (self.every == 0 or n % self.every != 0):
            return False
        extra = {"run": self.run_info, "gts": stack_poses(list(gts)), "next_index": int(frame_index) + 1,
                 "wall_s": float(wall_s)}
        save_checkpoint(slam, self.path, extra=extra)
        self.saved_frames = n
        log.debug("checkpoint: %d frames -> %s", n, self.path)
        return True

    def remove(self) -> None:
        """Delete the checkpoint of a run that finished (its outputs are complete)."""
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


def open_resume(run_dir, device=None):
    """(Checkpoint, dataset) to continue the run in ``run_dir``: reads ``run_dir/checkpoint.pkl`` (arrays on
    ``device``, default the saved one) and reopens its dataset with the saved options, checking that the
    dataset still has the same frames. Raises FileNotFoundError / ValueError naming the file."""
    from lsw.io.color_camera import REGISTERED, ColorCameraChoice, choice_from_record
    from lsw.io.datasets import open_dataset

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"--resume {run_dir}: no such folder")
    path = run_dir / CHECKPOINT_NAME
    if not path.is_file():
        raise FileNotFoundError(f"--resume {run_dir}: no {CHECKPOINT_NAME} (the run finished, or was started "
                                f"without --checkpoint-every and not interrupted)")
    for stale in run_dir.glob(f".{CHECKPOINT_NAME}.*.tmp"):  # left by a save that was killed
        with contextlib.suppress(OSError):
            stale.unlink()
    ck = read_checkpoint(path, device=device)
    info = ck.extra.get("run")
    if not isinstance(info, dict) or not isinstance(info.get("dataset"), str) or "next_index" not in ck.extra:
        raise ValueError(f"{path}: not a checkpoint of 'lsw run' (no dataset information)")
    _check_run_extra(path, ck.extra)
    try:    # the colour camera the run used (a checkpoint older than the key: registered, lsw had no model)
        camera = (choice_from_record(info["color_camera"], str(path)) if "color_camera" in info
                  else ColorCameraChoice(REGISTERED))
        ds = open_dataset(info["dataset"], stride=info.get("stride", 1), max_frames=info.get("max_frames"),
                          input=getattr(ck.slam.cfg, "input", None), color_camera=camera)  # + a recording's topics
    except (ValueError, OSError) as exc:
        raise type(exc)(f"--resume {run_dir}: {exc}") from None
    if "dataset_len" in info and len(ds) != info["dataset_len"]:
        raise ValueError(f"--resume {run_dir}: dataset {info['dataset']} now has {len(ds)} frames, the run "
                         f"started with {info['dataset_len']}")
    return ck, ds


def _poses_ok(gts) -> bool:
    """A list (of poses or None), or the (N,4,4) float64 array ``lsw.slam.records.stack_poses`` makes."""
    if isinstance(gts, np.ndarray):
        return gts.dtype == np.float64 and gts.ndim == 3 and gts.shape[1:] == (4, 4)
    return isinstance(gts, list)


def _check_run_extra(path, extra: dict) -> None:
    """The types of what ``RunCheckpointer`` stores (a ValueError naming ``path`` otherwise)."""
    info = extra["run"]

    def count(v, lo, none=False):
        return (v is None and none) or (isinstance(v, int) and not isinstance(v, bool) and v >= lo)
    problems = [k for k, ok in (("run.stride", count(info.get("stride", 1), 1)),
                                ("run.max_frames", count(info.get("max_frames"), 1, none=True)),
                                ("run.dataset_len", count(info.get("dataset_len", 0), 0)),
                                ("run.checkpoint_every", count(info.get("checkpoint_every", 0), 0)),
                                ("run.color_camera", isinstance(info.get("color_camera"), (dict, type(None)))),
                                ("next_index", count(extra.get("next_index"), 0)),
                                ("gts", _poses_ok(extra.get("gts", []))),
                                ("wall_s", isinstance(extra.get("wall_s", 0.0), (int, float)))) if not ok]
    if problems:
        raise ValueError(f"{path}: corrupt run information ({', '.join(problems)})")


def is_out_of_memory(exc: BaseException) -> bool:
    """True for Warp's allocation failures ("Failed to allocate N bytes on device ...") and CUDA OOM."""
    text = str(exc).lower()
    return isinstance(exc, (RuntimeError, MemoryError)) and (
        isinstance(exc, MemoryError) or "failed to allocate" in text or "out of memory" in text)


def out_of_memory_error(exc: BaseException, device: str, checkpoint=None) -> ValueError:
    """The one-line error the CLI prints for an allocation failure (no fallback: the frame in progress
    is lost; the last checkpoint, if any, can be resumed, also on another device)."""
    first = (str(exc).splitlines() or [type(exc).__name__])[0]
    if checkpoint is not None and Path(checkpoint).is_file():
        hint = (f"the last checkpoint ({checkpoint}) is intact: resume with 'lsw run --resume "
                f"{Path(checkpoint).parent}' (add --device cpu to continue on the CPU)")
    else:
        hint = "reduce memory (e.g. --set run.downscale=2) or use --checkpoint-every N to be able to resume"
    return ValueError(f"out of memory on device {device} ({first}); {hint}")
