"""Common machinery of the RGB-D dataset loaders.

A loader parses its index files when opened (cheap) into a list of :class:`FrameRecord` and
decodes images only in ``ds[i]`` (lazy). Every loaded frame is checked:

- colour and depth must have the same size, and that size must match the intrinsics — unless the
  dataset has a colour camera of its own (``color_camera``, a :class:`ColorCamera`: an unregistered
  sensor): then the colour must have the colour camera's size and the depth the depth intrinsics' size,
  and the colour is registered onto the depth camera (:func:`lsw.io.color_registration.register_color`),
  so frames come at the depth size with the depth intrinsics, ``Frame.color_valid`` saying where the
  colour is a real observation. ``color_camera`` comes from the loader option (``"auto"``: the folder's
  ``color_camera.yaml``, else the loader's ``default_color_camera``; ``"registered"``; a file; a
  ColorCamera; see :class:`lsw.io.color_camera.ColorCameraChoice`);
- depth becomes float32 metres, 0 = invalid (NaN / inf / negative and the invalid code of 16-bit
  depth, 65535 — the sensor's saturation / "no reading" value, never a real measurement at the
  datasets' scales, e.g. 13.1 m in TUM — become 0);
- a ground-truth pose must be a finite rigid 4x4 transform (``lsw.geometry.rigid_error`` <=
  ``pose_tol`` = 1e-3: the 7-Scenes KinectFusion poses are printed with 8 digits and reach 2.2e-4).

``ds[i]`` raises :class:`BadFrameError` (a ValueError) naming the file; iterating skips such a
frame with ``logging.warning`` naming the file, and raises ValueError after
``max_consecutive_bad`` bad frames in a row or when no frame at all could be read.

A frame whose depth has no valid pixel is returned as it is (the SLAM side decides) and flagged
by a ``logging.warning`` and by its index in ``ds.empty_depth_indices``.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lsw.geometry import rigid_error
from lsw.io import images
from lsw.io.color_camera import as_choice
from lsw.io.types import ColorCamera, Frame, Intrinsics

log = logging.getLogger("lsw.io")


class BadFrameError(ValueError):
    """One frame of a dataset cannot be used (unreadable file, size mismatch, bad pose)."""


@dataclass
class FrameRecord:
    """Where one frame lives: colour / depth files, timestamp [s or frame number], c2w or None."""

    rgb_path: Path
    depth_path: Path
    timestamp: float
    c2w: np.ndarray | None = None
    pose_error: str | None = None  # a per-frame pose file that could not be parsed


def _check_count(name, value, minimum, allow_none=False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class RGBDDataset:
    """Random-access, lazily decoded RGB-D sequence. Subclasses build ``records`` and set ``kind``.

    Attributes: ``kind`` (str), ``name`` (folder name), ``root`` (Path), ``intrinsics``
    (:class:`Intrinsics` of the frames as returned, after resizing/cropping), ``depth_scale``
    (stored units per metre), ``empty_depth_indices`` (set of indices seen with all-zero depth),
    ``color_camera`` (:class:`ColorCamera` of an unregistered sensor, or None: colour registered to depth).
    """

    kind = "base"
    depth_invalid_value: int | None = 65535   # uint16 saturation code (None: keep it as a depth)
    pose_tol = 1e-3
    default_color_camera: ColorCamera | None = None   # the colour camera of the format, None: registered

    def __init__(self, root, records, intrinsics: Intrinsics, depth_scale: float, *, stride=1,
                 max_frames=None, crop=0, max_consecutive_bad=10, name=None, color_camera=None):
        self.root = Path(root)
        stride = _check_count("stride", stride, 1)
        max_frames = _check_count("max_frames", max_frames, 1, allow_none=True)
        self.max_consecutive_bad = _check_count("max_consecutive_bad", max_consecutive_bad, 1)
        crop = _check_count("crop", crop, 0)
        try:
            depth_scale = float(depth_scale)
        except (TypeError, ValueError):
            raise ValueError(f"{self.root}: depth_scale must be a number, got {depth_scale!r}") from None
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"{self.root}: depth_scale must be > 0, got {depth_scale}")
        self.depth_scale = depth_scale
        records = list(records)[::stride]
        if max_frames is not None:
            records = records[:max_frames]
        if not records:
            raise ValueError(f"{self.root}: no frames found for a {self.kind} dataset")
        self._records = records
        self.stride = stride
        self.crop = crop
        self.source_intrinsics = intrinsics  # of the images after loader resizing, before crop
        self.intrinsics = intrinsics.cropped(crop) if crop else intrinsics
        self.name = name or self.root.resolve().name
        self.empty_depth_indices: set[int] = set()
        self.color_camera = as_choice(color_camera).resolve(self.root, self._default_color_camera(intrinsics),
                                                            intrinsics)
        if self.color_camera is not None:
            transform = self._image_transform()
            if transform is not None:
                raise ValueError(f"{self.root}: this {self.kind} dataset {transform}, which a separate colour camera "
                                 f"({self.color_camera.source}) does not support; use input.color_camera=registered")
            log.info("%s: colour camera %s (fx=%g fy=%g, %.1f mm from the depth camera) registered onto depth",
                     self.root, self.color_camera.source, self.color_camera.intrinsics.fx,
                     self.color_camera.intrinsics.fy, 1000 * self.color_camera.baseline)

    # ---- sequence protocol -------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._records)

    def __getitem__(self, i) -> Frame:
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"dataset index must be an integer, got {type(i).__name__}")
        n = len(self._records)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")
        return self._load_checked(int(i), self._records[i])

    def _load_checked(self, i: int, rec) -> Frame:
        """``_load`` with the readers' errors as BadFrameError naming the frame."""
        return self._checked(i, self._load, i, rec)

    def _checked(self, i: int, fn, *args):
        """``fn(*args)`` with the readers' errors as BadFrameError naming frame ``i``."""
        try:
            return fn(*args)
        except BadFrameError:
            raise
        except Exception as e:  # ValueError/OSError from the readers, cv2.error from resize/remap
            if isinstance(e, (ValueError, OSError)) or type(e).__module__.startswith("cv2"):
                raise BadFrameError(f"{self.kind} frame {i}: {e}") from None
            raise

    def __iter__(self):
        return self._iterate(self.__getitem__)

    def iter_prefetch(self, workers: int = 2, ahead: int = 4, device=None):
        """Like ``iter(ds)`` (same frames, same skips and errors) but decodes up to ``ahead``
        frames in ``workers`` background threads (OpenCV decoding releases the GIL).

        ``device``: None registers the colour of a dataset with a colour camera in the loader threads (on
        the CPU); a Warp device registers it on that device in the iterating thread, the threads only
        decoding (for a CUDA device: the kernels take ~1 ms there, ~30 ms on the CPU's one thread a launch)."""
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        workers = _check_count("workers", workers, 1)
        ahead = _check_count("ahead", ahead, 1)
        on_device = self.color_camera is not None and device is not None
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="lsw-load") as pool:
            pending = deque()
            nxt = 0

            def submit(i):
                if on_device:
                    return pool.submit(self._checked, i, self._decode, i, self._records[i])
                return pool.submit(self.__getitem__, i)

            def get(i):
                nonlocal nxt
                while nxt < len(self) and len(pending) < ahead:
                    pending.append(submit(nxt))
                    nxt += 1
                done = pending.popleft().result()
                return self._checked(i, self._finish, done, device) if on_device else done

            try:
                yield from self._iterate(get)
            finally:
                for fut in pending:
                    fut.cancel()

    def _iterate(self, get):
        bad_run = 0
        yielded = 0
        for i in range(len(self)):
            try:
                frame = get(i)
            except BadFrameError as e:
                bad_run += 1
                log.warning("skipping %s", e)
                if bad_run >= self.max_consecutive_bad:
                    raise ValueError(f"{self.root}: {bad_run} bad frames in a row (last: {e}); giving up") from None
                continue
            bad_run = 0
            yielded += 1
            yield frame
        if yielded == 0:
            raise ValueError(f"{self.root}: none of the {len(self)} frames could be read")

    def __repr__(self) -> str:
        k = self.intrinsics
        return (f"<{type(self).__name__} {self.name!r}: {len(self)} frames, {k.width}x{k.height}, "
                f"fx={k.fx:g} fy={k.fy:g}>")

    # ---- metadata without decoding images -----------------------------------------------------
    @property
    def timestamps(self) -> np.ndarray:
        """(N,) float64 timestamps of all frames."""
        return np.array([r.timestamp for r in self._records], dtype=np.float64)

    @property
    def gt_poses(self) -> np.ndarray | None:
        """(N,4,4) float64 ground-truth c2w (NaN where a frame has none), or None if none has one."""
        if all(r.c2w is None for r in self._records):
            return None
        out = np.full((len(self._records), 4, 4), np.nan)
        for k, r in enumerate(self._records):
            if r.c2w is not None:
                out[k] = r.c2w
        return out

    # ---- loading ------------------------------------------------------------------------------
    def read_stored(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``i``'s colour (H,W,3) float32 and depth (H,W) float32 metres as stored: no registration,
        resizing, undistortion or crop (what ``lsw calibrate`` fits the colour camera on)."""
        rec = self._records[int(i)]
        return self._read_rgb(rec), self._read_depth(rec)

    def _read_rgb(self, rec: FrameRecord) -> np.ndarray:
        return images.read_color(rec.rgb_path)

    def _read_depth(self, rec: FrameRecord) -> np.ndarray:
        return images.read_depth(rec.depth_path, self.depth_scale, self.depth_invalid_value)

    def _adjust(self, rgb, depth, rec):
        """Hook for per-dataset resizing / undistortion of registered frames; returns (rgb, depth)."""
        return rgb, depth

    def _default_color_camera(self, intrinsics: Intrinsics) -> ColorCamera | None:
        """The format's colour camera for depth images of ``intrinsics`` (``default_color_camera``)."""
        return self.default_color_camera

    def _image_transform(self) -> str | None:
        """What ``_adjust`` does to the images that a colour camera model cannot follow (e.g.
        "undistorts its images"), or None."""
        return None

    def _decode(self, i: int, rec: FrameRecord) -> "DecodedFrame":
        """Read and check the images of a frame (colour at the colour camera's size when there is one)."""
        rgb = self._read_rgb(rec)
        depth = self._read_depth(rec)
        k = self.source_intrinsics
        if self.color_camera is None:
            rgb, depth = self._adjust(rgb, depth, rec)
            if rgb.shape[:2] != depth.shape:
                raise BadFrameError(
                    f"{self.kind} frame {i}: colour {rec.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]} but depth "
                    f"{rec.depth_path} is {depth.shape[1]}x{depth.shape[0]}")
            if rgb.shape[:2] != (k.height, k.width):
                raise BadFrameError(
                    f"{self.kind} frame {i}: {rec.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}, "
                    f"the intrinsics expect {k.width}x{k.height}")
            return DecodedFrame(i, rec, rgb, depth)
        kc = self.color_camera.intrinsics
        if rgb.shape[:2] != (kc.height, kc.width):
            raise BadFrameError(f"{self.kind} frame {i}: colour {rec.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}, "
                                f"the colour camera ({self.color_camera.source}) expects {kc.width}x{kc.height}")
        if depth.shape != (k.height, k.width):
            raise BadFrameError(f"{self.kind} frame {i}: depth {rec.depth_path} is {depth.shape[1]}x{depth.shape[0]}, "
                                f"the depth intrinsics expect {k.width}x{k.height}")
        return DecodedFrame(i, rec, rgb, depth)

    def _registered(self, decoded: "DecodedFrame", device) -> tuple:
        """(rgb, depth, color_valid) at the depth size before cropping: the colour registered onto the depth
        camera on ``device`` when the dataset has a colour camera (color_valid None otherwise)."""
        if self.color_camera is None:
            return decoded.rgb, decoded.depth, None
        from lsw.io.color_registration import register_color   # Warp: ~2 s to import, only with a colour camera
        rgb, valid = register_color(decoded.rgb, decoded.depth, self.source_intrinsics, self.color_camera,
                                    device=device)
        return rgb, decoded.depth, valid

    def _load(self, i: int, rec: FrameRecord) -> Frame:
        return self._finish(self._decode(i, rec), "cpu")

    def _finish(self, decoded: "DecodedFrame", device) -> Frame:
        """The Frame of decoded images: colour registered (on ``device``), cropped, pose checked."""
        i, rec = decoded.index, decoded.record
        rgb, depth, color_valid = self._registered(decoded, device)
        if self.crop:
            c = self.crop
            rgb, depth = rgb[c:-c, c:-c], depth[c:-c, c:-c]
            color_valid = None if color_valid is None else color_valid[c:-c, c:-c]
        c2w = None
        if rec.pose_error is not None:
            raise BadFrameError(f"{self.kind} frame {i}: {rec.pose_error}")
        if rec.c2w is not None:
            c2w = np.asarray(rec.c2w, dtype=np.float64)
            if not np.all(np.isfinite(c2w)):
                raise BadFrameError(f"{self.kind} frame {i} ({rec.rgb_path}): ground-truth pose is not finite")
            err = rigid_error(c2w)
            if err > self.pose_tol:
                raise BadFrameError(f"{self.kind} frame {i} ({rec.rgb_path}): ground-truth pose is not rigid "
                                    f"(error {err:.2e} > {self.pose_tol:.0e})")
        if not np.any(depth > 0):
            if i not in self.empty_depth_indices:
                log.warning("%s frame %d: depth %s has no valid pixel", self.kind, i, rec.depth_path)
            self.empty_depth_indices.add(i)
        return Frame(index=i, timestamp=float(rec.timestamp), rgb=np.ascontiguousarray(rgb),
                     depth=np.ascontiguousarray(depth), c2w_gt=c2w, source=str(rec.rgb_path),
                     color_valid=None if color_valid is None else np.ascontiguousarray(color_valid))


@dataclass
class DecodedFrame:
    """The checked images of frame ``index`` before registration and cropping (``RGBDDataset._decode``)."""

    index: int
    record: FrameRecord
    rgb: np.ndarray       # (Hc,Wc,3) float32: the colour camera's size, or the depth size without one
    depth: np.ndarray     # (H,W) float32 metres


# ---- helpers shared by the loaders ----------------------------------------------------------------
def read_matrix(path, shape, what="matrix") -> np.ndarray:
    """Read a whitespace-separated text matrix of the given shape (float64); ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: {what} file not found")
    try:
        vals = np.array(path.read_text(encoding="utf-8", errors="strict").replace(",", " ").split(),
                        dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        raise ValueError(f"{path}: {what} file contains non-numeric text") from None
    n = int(np.prod(shape))
    if vals.size != n:
        raise ValueError(f"{path}: {what} file has {vals.size} numbers, expected {n}")
    return vals.reshape(shape)


def intrinsics_from_K(K, width, height, source="") -> Intrinsics:
    """Intrinsics from a (>=3, >=3) camera matrix; ValueError naming ``source`` if invalid."""
    K = np.asarray(K, dtype=np.float64)
    try:
        return Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], width, height)
    except ValueError as e:
        raise ValueError(f"{source}: {e}") from None


def try_read_pose(path) -> tuple[np.ndarray | None, str | None]:
    """A per-frame 4x4 pose file -> (c2w, None), (None, None) if absent, (None, message) if unreadable."""
    path = Path(path)
    if not path.is_file():
        return None, None
    try:
        return read_matrix(path, (4, 4), "pose"), None
    except (ValueError, OSError) as e:
        return None, str(e)


def first_image_size(paths, what="image") -> tuple[int, int]:
    """(width, height) of the first readable image among the first 10 paths; ValueError if none."""
    paths = list(paths)
    for p in paths[:10]:
        try:
            return images.image_size(p)
        except (ValueError, OSError):
            continue
    first = paths[0] if paths else "-"
    raise ValueError(f"none of the first {min(10, len(paths))} {what}s can be read (first: {first})")


def sorted_files(folder, patterns) -> list[Path]:
    """Files in ``folder`` matching any glob pattern, sorted by (numeric part, name)."""
    import re

    folder = Path(folder)
    seen = {}
    for pat in patterns:
        for p in folder.glob(pat):
            if p.is_file():
                seen[p.name] = p

    def key(p: Path):
        nums = re.findall(r"\d+", p.stem)
        return (int(nums[-1]) if nums else -1, p.name)

    return sorted(seen.values(), key=key)
