"""A recording as an RGB-D dataset: :class:`RecordingDataset` (kind ``rosbag``, or ``realsense`` for a
RealSense SDK file), the same sequence protocol as the folder loaders (``len``, ``ds[i]``, iteration).

Opening reads the bag's index, the first message of each image and CameraInfo topic, the extrinsics
and the ground-truth topic — never the images. Then:

- time base (``input.stamp``): ``header`` — each message's ``header.stamp`` (the sensor's capture
  time; read from the first bytes of the serialised messages in one pass, nothing decoded), ``log`` —
  the time the recorder stored (receive time; a RealSense SDK file stores the frame time), ``auto`` —
  header stamps when every colour and depth message has a non-zero one, else log times;
- pairing: each colour message takes the nearest depth message within ``input.max_dt`` seconds on that
  time base, one to one (a depth message contested by two colour ones goes to the nearer); ``pairing``
  holds the counts of frames and of unpaired colour and depth messages and the time base (logged);
- frame times: the colour message's time on that base [s], frames in its order; ground truth
  (``input.gt_topic``) on the same base (its header stamps under ``header``; log times, with a
  warning, when its messages carry none) interpolated to it (translation linear, rotation on SO(3))
  across gaps up to ``input.gt_max_dt``, else None;
- iteration streams the paired messages in file order (each chunk read once, a message kept only until
  its frame is made: memory independent of the bag's length); ``ds[i]`` reads the two messages through
  the bag's index;
- depth: 16-bit units / depth scale (``input.depth_scale``, RealSense depth units, else 1000 = mm),
  32FC1 in metres; CameraInfo distortion (plumb_bob, rational_polynomial) undistorted with OpenCV to the
  same K (colour bilinear, depth nearest);
- unregistered streams: ``color_camera`` is the :class:`lsw.io.types.ColorCamera` of the colour stream
  (None when registered); the base loader registers the (undistorted) colour onto the depth camera
  (:func:`lsw.io.color_registration.register_color`), as for any folder with a colour camera.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from lsw.geometry import make_pose, so3_exp, so3_log
from lsw.io import images
from lsw.io.color_camera import REGISTERED
from lsw.io.datasets.base import BadFrameError, FrameRecord, RGBDDataset
from lsw.io.recordings import calibration as calib
from lsw.io.recordings.bag import BagSource
from lsw.io.recordings.messages import decode_color, decode_depth
from lsw.io.recordings.streams import INFO_TYPE, is_realsense, select_streams

log = logging.getLogger("lsw.io")

_OPTION_DEFAULTS = {"rgb_topic": "", "depth_topic": "", "color_info_topic": "", "depth_info_topic": "",
                    "gt_topic": "", "gt_frame": "", "max_dt": 0.02, "gt_max_dt": 0.1, "depth_scale": 0.0,
                    "stamp": "auto"}
STAMP_CHOICES = ("auto", "header", "log")


@dataclass
class InputOptions:
    """The recording keys of ``lsw.config.InputConfig`` (see there); built by :func:`input_options`."""
    rgb_topic: str = ""
    depth_topic: str = ""
    color_info_topic: str = ""
    depth_info_topic: str = ""
    gt_topic: str = ""
    gt_frame: str = ""
    max_dt: float = 0.02
    gt_max_dt: float = 0.1
    depth_scale: float = 0.0
    stamp: str = "auto"


def input_options(value) -> InputOptions:
    """InputOptions from an InputConfig (or any object with those attributes), a dict, or None."""
    if value is None:
        return InputOptions()
    if isinstance(value, dict):
        unknown = sorted(set(value) - set(_OPTION_DEFAULTS))
        if unknown:
            raise ValueError(f"input options: unknown key(s) {', '.join(unknown)}")
        opts = InputOptions(**value)
    else:
        opts = InputOptions(**{k: getattr(value, k, d) for k, d in _OPTION_DEFAULTS.items()})
    if opts.stamp not in STAMP_CHOICES:
        raise ValueError(f"input.stamp must be one of {', '.join(STAMP_CHOICES)}, got {opts.stamp!r}")
    return opts


@dataclass
class MessageFrame(FrameRecord):
    """A frame of a recording: the positions of its colour and depth messages in their topics."""
    rgb_k: int = 0
    depth_k: int = 0
    rgb_raw: object = None       # the messages' bytes when streamed (else read through the index)
    depth_raw: object = None


def pair_by_time(t_color: np.ndarray, t_depth: np.ndarray, max_dt_ns: int) -> list[tuple[int, int]]:
    """One-to-one (colour index, depth index) pairs, nearest within ``max_dt_ns``, in colour order
    (neither array needs to be sorted)."""
    if len(t_color) == 0 or len(t_depth) == 0:
        return []
    order = np.argsort(t_depth, kind="stable")
    t_sorted = t_depth[order]
    j = np.clip(np.searchsorted(t_sorted, t_color), 1, len(t_sorted) - 1) if len(t_sorted) > 1 else \
        np.zeros(len(t_color), dtype=np.int64)
    if len(t_sorted) > 1:
        left = np.abs(t_color - t_sorted[j - 1]) <= np.abs(t_sorted[j] - t_color)
        j = np.where(left, j - 1, j)
    dt = np.abs(t_sorted[j] - t_color)
    taken: dict[int, int] = {}
    for i in np.argsort(dt, kind="stable"):
        if dt[i] <= max_dt_ns and int(j[i]) not in taken:
            taken[int(j[i])] = int(i)
    return sorted((i, int(order[d])) for d, i in taken.items())


def image_times(source, rgb: str, depth: str, stamp: str):
    """(colour times, depth times, base): per message in log-time order, the times [ns] to pair on and
    "header stamps" / "log times" (``stamp``: "auto" | "header" | "log", see the module doc)."""
    logs = source.times(rgb), source.times(depth)
    if stamp == "log":
        return logs[0], logs[1], "log times"
    heads = source.header_stamps([rgb, depth])
    missing = {t: int(np.count_nonzero(heads[t] <= 0)) for t in (rgb, depth)}
    if not any(missing.values()):
        return heads[rgb], heads[depth], "header stamps"
    what = "; ".join(f"{n} of {len(heads[t])} messages of {t}" for t, n in missing.items() if n)
    if stamp == "header":
        raise ValueError(f"{source.path}: input.stamp is header but {what} have no header stamp (zero); use "
                         f"input.stamp=log (or auto)")
    return logs[0], logs[1], f"log times ({what} have no header stamp)"


def interpolate_poses(t_query: np.ndarray, t_pose: np.ndarray, poses: np.ndarray, max_gap_ns: int) -> list:
    """Poses at ``t_query`` [ns]: linear in translation, geodesic in rotation between the two samples
    around each query when they are at most ``max_gap_ns`` apart (a query on a sample takes it); None
    outside the samples or across a longer gap."""
    out = []
    for t in t_query:
        k = int(np.searchsorted(t_pose, t))
        if k < len(t_pose) and t_pose[k] == t:
            out.append(poses[k].copy())
            continue
        if k == 0 or k == len(t_pose) or t_pose[k] - t_pose[k - 1] > max_gap_ns:
            out.append(None)
            continue
        s = float(t - t_pose[k - 1]) / float(t_pose[k] - t_pose[k - 1])
        A, B = poses[k - 1], poses[k]
        R = A[:3, :3] @ so3_exp(s * so3_log(A[:3, :3].T @ B[:3, :3]))
        out.append(make_pose(R, (1 - s) * A[:3, 3] + s * B[:3, 3]))
    return out


class RecordingDataset(RGBDDataset):
    """A ROS 1 / ROS 2 bag or RealSense SDK file (module doc). Extra attributes: ``source`` (BagSource),
    ``streams`` (the topics used and why), ``color_camera`` (ColorCamera or None), ``pairing`` (counts),
    ``damage`` (None, or why the bag's end is unusable)."""

    kind = "rosbag"

    def __init__(self, root, *, stride=1, max_frames=None, crop=0, max_consecutive_bad=10, input=None):
        opts = input_options(input)
        self.source = BagSource(root)
        self.damage = self.source.damage
        self._maps: dict = {}
        try:
            if is_realsense(self.source.topics):
                self.kind = "realsense"
            self.streams = select_streams(self.source, opts)
            self._cameras(opts)
            records = self._frames(opts)
            root = Path(root)
            super().__init__(root, records, calib.intrinsics_of(self.depth_model), self._scale, stride=stride,
                             max_frames=max_frames, crop=crop, max_consecutive_bad=max_consecutive_bad,
                             name=root.stem if root.is_file() else root.name,
                             color_camera=self.color_camera if self.color_camera is not None else REGISTERED)
        except BaseException:
            self.source.close()
            raise

    # ---- opening -----------------------------------------------------------------------------
    def _cameras(self, opts) -> None:
        src, st = self.source, self.streams
        color = calib.read_camera(src, st.color_info, "colour")
        depth = calib.read_camera(src, st.depth_info, "depth")
        registered = calib.is_registered(st, depth, color)
        if depth is None:
            if color is None or not registered:
                infos = [t for t, i in src.topics.items() if i.msgtype == INFO_TYPE]
                raise ValueError(f"{src.path}: no CameraInfo for the depth topic {st.depth} (CameraInfo topics: "
                                 f"{', '.join(infos) or 'none'}); name one with --set input.depth_info_topic=TOPIC")
            depth = color
        self.depth_model, self.color_model = depth, color or depth
        self.color_camera = None if registered else calib.color_camera_of(src, st, depth, color,
                                                                          self.kind == "realsense")
        units = calib.realsense_depth_units(src) if self.kind == "realsense" else None
        self._scale = opts.depth_scale or (1.0 / units if units else 1000.0)

    def _frames(self, opts) -> list:
        src, st = self.source, self.streams
        src.index([st.rgb, st.depth])
        t_rgb, t_depth, base = image_times(src, st.rgb, st.depth, opts.stamp)
        pairs = sorted(pair_by_time(t_rgb, t_depth, int(round(opts.max_dt * 1e9))), key=lambda p: t_rgb[p[0]])
        self.pairing = {"frames": len(pairs), "color_messages": len(t_rgb), "depth_messages": len(t_depth),
                        "unpaired_color": len(t_rgb) - len(pairs), "unpaired_depth": len(t_depth) - len(pairs),
                        "max_dt": opts.max_dt, "stamp": base.split(" (")[0]}
        log.info("%s: %d frames from %s + %s paired on %s; %d colour and %d depth messages without a partner "
                 "within %.3f s", src.path, len(pairs), st.rgb, st.depth, base, self.pairing["unpaired_color"],
                 self.pairing["unpaired_depth"], opts.max_dt)
        if not pairs:
            raise ValueError(f"{src.path}: no colour message of {st.rgb} has a depth message of {st.depth} within "
                             f"{opts.max_dt} s on their {base} (raise input.max_dt)")
        t_frames = np.array([t_rgb[i] for i, _ in pairs], dtype=np.int64)
        c2ws = [None] * len(pairs)
        if opts.gt_topic:
            t_gt, poses = calib.gt_poses(src, opts.gt_topic, opts.gt_frame, header=base == "header stamps")
            c2ws = interpolate_poses(t_frames, t_gt, poses, int(round(opts.gt_max_dt * 1e9)))
        return [MessageFrame(f"{src.path}:{st.rgb}#{i}", f"{src.path}:{st.depth}#{d}", float(t) * 1e-9, c2w,
                             rgb_k=i, depth_k=d) for (i, d), t, c2w in zip(pairs, t_frames, c2ws)]

    # ---- reading -----------------------------------------------------------------------------
    def _message(self, topic: str, k: int, label: str, raw=None):
        if raw is None:
            try:
                raw = self.source.read(topic, k)
            except ValueError:
                raise
            except Exception as exc:   # rosbags' reader errors on a damaged chunk
                raise BadFrameError(f"{label}: cannot be read ({' '.join(map(str, exc.args)) or type(exc).__name__})") from None
        return self.source.deserialize(raw, self.source.topics[topic].msgtype, label)

    def _read_rgb(self, rec: MessageFrame) -> np.ndarray:
        """The colour image, undistorted when its CameraInfo has distortion (before any registration)."""
        rgb = decode_color(self._message(self.streams.rgb, rec.rgb_k, rec.rgb_path, rec.rgb_raw), rec.rgb_path)
        if not self.color_model.distorted:
            return rgb
        return np.clip(self._undistort(rgb, self.color_model, nearest=False), 0.0, 1.0)

    def _read_depth(self, rec: MessageFrame) -> np.ndarray:
        msg = self._message(self.streams.depth, rec.depth_k, rec.depth_path, rec.depth_raw)
        arr, unit = decode_depth(msg, rec.depth_path)
        m = self.depth_model
        if arr.shape != (m.height, m.width):
            raise BadFrameError(f"{rec.depth_path}: depth is {arr.shape[1]}x{arr.shape[0]}, its CameraInfo "
                                f"({self.streams.depth_info}) says {m.width}x{m.height}")
        if unit == "metres":
            depth = images.depth_from_raw(arr, 1.0)
        else:
            depth = images.depth_from_raw(arr, self.depth_scale, self.depth_invalid_value)
        return self._undistort(depth, self.depth_model, nearest=True)

    def _undistort(self, img, model, nearest: bool):
        if not model.distorted:
            return img
        import cv2
        key = (id(model), nearest)
        if key not in self._maps:
            self._maps[key] = cv2.initUndistortRectifyMap(model.K, model.D, None, model.K,
                                                          (model.width, model.height), cv2.CV_32FC1)
        if img.shape[:2] != (model.height, model.width):
            return img            # the size checks report it
        mx, my = self._maps[key]
        return cv2.remap(img, mx, my, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)


    # ---- streaming ---------------------------------------------------------------------------
    def __iter__(self):
        return self._iterate(self._streamed_getter())

    def iter_prefetch(self, workers: int = 2, ahead: int = 4, device=None):
        """Like ``iter(ds)``; messages are read in this thread in file order and, for JPEG / PNG /
        compressedDepth streams, decoded in ``workers`` threads up to ``ahead`` frames ahead (the codecs
        release the GIL; raw images are decoded here: threads only add overhead to them, measured).
        ``device``: as :meth:`RGBDDataset.iter_prefetch` (registers the colour on that device in this thread)."""
        from concurrent.futures import ThreadPoolExecutor
        on_device = self.color_camera is not None and device is not None
        if not any(self.source.topics[t].msgtype.endswith("CompressedImage") for t in (self.streams.rgb,
                                                                                        self.streams.depth)):
            yield from self._iterate(self._streamed_getter(device=device if on_device else None))
            return
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="lsw-decode") as pool:
            yield from self._iterate(self._streamed_getter(pool, ahead, device if on_device else None))

    def _streamed_getter(self, pool=None, ahead: int = 4, device=None):
        """get(i) for ``_iterate``: frame i from one pass over the bag (see the module doc); with ``device``
        the colour is registered on that device in the calling thread."""
        st, recs = self.streams, self._records
        last_use = {}
        for n, r in enumerate(recs):
            last_use[(st.rgb, r.rgb_k)] = n
            last_use[(st.depth, r.depth_k)] = n
        stream = [self.source.stream({st.rgb: {r.rgb_k for r in recs}, st.depth: {r.depth_k for r in recs}})]
        buf: dict = {}

        def with_messages(i):
            r = recs[i]
            keys = ((st.rgb, r.rgb_k), (st.depth, r.depth_k))
            while stream[0] is not None and any(k not in buf for k in keys):
                try:
                    topic, k, raw = next(stream[0])
                except StopIteration:
                    stream[0] = None
                    break
                except Exception as exc:   # a damaged chunk: the rest is read message by message
                    log.warning("%s: streaming stopped (%s); reading the remaining frames one by one",
                                self.source.path, " ".join(map(str, exc.args)) or type(exc).__name__)
                    stream[0] = None
                    break
                buf[(topic, k)] = raw
            out = replace(r, rgb_raw=buf.get(keys[0]), depth_raw=buf.get(keys[1]))
            for k in keys:
                if last_use.get(k, -1) <= i:
                    buf.pop(k, None)
            return out

        def load(i, rec):   # in a decode thread, or here
            if device is None:
                return self._load_checked(i, rec)
            return self._checked(i, self._decode, i, rec)

        def finish(i, loaded):
            return loaded if device is None else self._checked(i, self._finish, loaded, device)

        if pool is None:
            return lambda i: finish(i, load(i, with_messages(i)))
        pending: dict = {}
        submitted = [0]

        def get(i):
            while submitted[0] < len(recs) and submitted[0] <= i + ahead:
                j = submitted[0]
                pending[j] = pool.submit(load, j, with_messages(j))
                submitted[0] += 1
            return finish(i, pending.pop(i).result())
        return get
