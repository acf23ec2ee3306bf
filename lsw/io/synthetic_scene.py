"""The synthetic benchmark room: triangle mesh, materials, intrinsics and camera trajectory (NumPy only).

World frame: metres, z up, the room spans x in [0, 5], y in [0, 4], z in [0, 2.6]. The camera moves in
the free middle of the room (x ~ 1.6..3.4, y ~ 1.6..2.4, z ~ 1.3..1.5) and looks at furniture standing
along the walls from about 1 to 3 m. Camera: OpenCV (x right, y down, z forward), pixel centres at
integer coordinates, principal point at the image centre ((W-1)/2, (H-1)/2).

The trajectory is a closed figure-of-eight (lemniscate of Gerono) whose two lobes look at the west and
the east half of the room; its pose at the crossing point is the same at s = 0, 0.5 and 1, so every
lobe ends where it began (a loop to close). "bench" flies both lobes, "small" the west lobe only (one
loop) and "tiny" the first 10 frames of "small". ``frames=N`` (``make_trajectory``, ``make_scene``)
cuts a size's path short or continues it past its end: the path is periodic (one figure-of-eight per
``period_frames``), so a long "small" or "tiny" run flies both lobes again and again (west, east, west,
...) and every frame of the default length keeps its pose.

The seed changes material colours, texture hashes and small jitter of the loose objects (boxes on
tables and shelves); the furniture frame and the trajectory depend on the size only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

ROOM = (5.0, 4.0, 2.6)                      # x, y, z extent in metres
CENTER = np.array([2.5, 2.0])               # centre of the camera's figure-of-eight
DEPTH_SCALE = 5000.0                        # TUM: stored uint16 = depth[m] * 5000
FPS = 30.0

# pattern kinds evaluated by the render kernel (lsw/io/synthetic.py)
PATTERN_NOISE, PATTERN_WOOD, PATTERN_TILES, PATTERN_CHECKER = 0, 1, 2, 3

# size -> (width, height, frames, trajectory parameters)
SIZES = {
    # tiny: the first 10 frames of "small" (a short arc, for tests)
    "tiny": dict(width=64, height=48, frames=10, lobes=1, period_frames=120, A=0.5, B=0.25, yaw=45.0),
    # small: the west lobe of the figure-of-eight (one loop), ~4 cm and ~2.5 deg per frame
    "small": dict(width=160, height=120, frames=60, lobes=1, period_frames=120, A=0.5, B=0.25, yaw=45.0),
    # bench: both lobes (two loops through the same crossing pose), <= 1.5 cm and <= ~1 deg per frame
    "bench": dict(width=640, height=480, frames=600, lobes=2, period_frames=600, A=0.9, B=0.4, yaw=80.0),
}


@dataclass
class SyntheticScene:
    """A room as one triangle mesh plus the camera path that films it.

    vertices: (V,3) float32 world metres; faces: (F,3) int32 (outward-facing boxes, inward-facing room);
    face_material: (F,) int32 index into the material table;
    material_color_a / material_color_b: (M,3) float32 albedo pair mixed by the pattern;
    material_params: (M,4) float32 = (pattern kind, pattern scale [m], contrast, hash seed);
    intrinsics: dict fx, fy, cx, cy, width, height, depth_scale;
    c2w: (N,4,4) float64 camera-to-world poses; timestamps: (N,) float64 seconds at 30 Hz;
    boxes: (K,7) float64 solid boxes (cx, cy, cz, hx, hy, hz, yaw) for clearance checks;
    size, seed: what built it.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    material_color_a: np.ndarray
    material_color_b: np.ndarray
    material_params: np.ndarray
    intrinsics: dict
    c2w: np.ndarray
    timestamps: np.ndarray
    boxes: np.ndarray
    size: str
    seed: int
    material_names: list = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.c2w.shape[0])


class _MeshBuilder:
    """Accumulates boxes/prisms as triangles with one material per solid."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.face_mat: list[np.ndarray] = []
        self.n_verts = 0
        self.mat_a: list = []
        self.mat_b: list = []
        self.mat_p: list = []
        self.mat_names: list[str] = []
        self.boxes: list = []

    def material(self, name: str, color, kind: int, scale: float, contrast: float = 1.0,
                 color_b=None, jitter: float = 0.06) -> int:
        """Add a material; colours get a small seeded jitter, the second colour defaults to a darker,
        hue-shifted version of the first. Returns the material id."""
        rng = self.rng
        a = np.clip(np.asarray(color, np.float64) + rng.uniform(-jitter, jitter, 3), 0.05, 0.95)
        if color_b is None:
            b = np.clip(a * rng.uniform(0.35, 0.55) + rng.uniform(-0.08, 0.08, 3), 0.02, 0.9)
        else:
            b = np.clip(np.asarray(color_b, np.float64) + rng.uniform(-jitter, jitter, 3), 0.02, 0.95)
        self.mat_a.append(a)
        self.mat_b.append(b)
        self.mat_p.append([float(kind), float(scale), float(contrast), float(rng.integers(1, 2**24))])
        self.mat_names.append(name)
        return len(self.mat_a) - 1

    def _add(self, v: np.ndarray, f: np.ndarray, mat: int):
        self.verts.append(v)
        self.faces.append(f + self.n_verts)
        self.face_mat.append(np.full(len(f), mat, np.int32))
        self.n_verts += len(v)

    def box(self, lo, hi, mat: int, yaw_deg: float = 0.0, inward: bool = False, solid: bool = True):
        """Axis-aligned box [lo, hi] (then rotated by ``yaw_deg`` about its vertical centre axis)."""
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        c = 0.5 * (lo + hi)
        h = 0.5 * (hi - lo)
        corners = np.array([[x, y, z] for z in (-1, 1) for y in (-1, 1) for x in (-1, 1)], np.float64) * h
        a = math.radians(yaw_deg)
        Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
        v = corners @ Rz.T + c
        # outward-facing quads (counter-clockwise seen from outside); corner index = x + 2y + 4z
        quads = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]
        f = []
        for q0, q1, q2, q3 in quads:
            f += [(q0, q1, q2), (q0, q2, q3)]
        f = np.array(f, np.int32)
        if inward:
            f = f[:, ::-1].copy()
        self._add(v.astype(np.float32), f, mat)
        if solid:
            self.boxes.append([*c, *h, a])

    def prism(self, center_xy, radius: float, z0: float, z1: float, sides: int, mat: int):
        """Closed vertical prism (a cylinder-like bin/pillar) with ``sides`` faces."""
        ang = np.arange(sides) * 2 * np.pi / sides
        ring = np.stack([center_xy[0] + radius * np.cos(ang), center_xy[1] + radius * np.sin(ang)], 1)
        v = np.concatenate([np.c_[ring, np.full(sides, z0)], np.c_[ring, np.full(sides, z1)],
                            [[center_xy[0], center_xy[1], z0], [center_xy[0], center_xy[1], z1]]])
        f = []
        for i in range(sides):
            j = (i + 1) % sides
            f += [(i, j, sides + j), (i, sides + j, sides + i)]
            f += [(2 * sides, j, i), (2 * sides + 1, sides + i, sides + j)]
        self._add(v.astype(np.float32), np.array(f, np.int32), mat)
        self.boxes.append([center_xy[0], center_xy[1], 0.5 * (z0 + z1), radius, radius, 0.5 * (z1 - z0), 0.0])


def _furniture(b: _MeshBuilder):
    """Build the room and its furniture into ``b`` (positions in metres, see the module docstring)."""
    rng = b.rng
    X, Y, Z = ROOM
    eps = 0.002  # gap that keeps touching solids from sharing (z-fighting) planes
    # --- room shell: floor tiles, painted walls, plain ceiling (inward-facing, one material per side)
    floor = b.material("floor", (0.62, 0.52, 0.40), PATTERN_TILES, 0.30, 1.0, color_b=(0.30, 0.24, 0.18))
    ceiling = b.material("ceiling", (0.85, 0.85, 0.82), PATTERN_NOISE, 0.40, 0.6)
    walls = [b.material(n, c, PATTERN_NOISE, 0.5, 1.0) for n, c in
             (("wall_south", (0.75, 0.70, 0.58)), ("wall_north", (0.55, 0.68, 0.78)),
              ("wall_west", (0.78, 0.62, 0.55)), ("wall_east", (0.60, 0.75, 0.58)))]
    b.box((0, 0, 0), (X, Y, Z), floor, inward=True, solid=False)
    # per-side materials for the shell's 12 triangles: bottom, top, y=0, y=Y, x=0, x=X
    b.face_mat[-1] = np.array([floor] * 2 + [ceiling] * 2 + [walls[0]] * 2 + [walls[1]] * 2
                              + [walls[2]] * 2 + [walls[3]] * 2, np.int32)

    wood = b.material("table_wood", (0.55, 0.36, 0.20), PATTERN_WOOD, 0.018, 1.0)
    metal = b.material("legs", (0.35, 0.35, 0.38), PATTERN_NOISE, 0.08, 0.7)

    def table(x0, y0, x1, y1, top_z, mat_top, thick=0.04, leg=0.05):
        b.box((x0, y0, top_z - thick), (x1, y1, top_z), mat_top)
        for lx, ly in ((x0 + 0.03, y0 + 0.03), (x1 - 0.03 - leg, y0 + 0.03),
                       (x0 + 0.03, y1 - 0.03 - leg), (x1 - 0.03 - leg, y1 - 0.03 - leg)):
            b.box((lx, ly, eps), (lx + leg, ly + leg, top_z - thick - eps), metal)

    def loose_box(cx, cy, z0, sx, sy, sz, name, color, kind=PATTERN_NOISE, scale=0.06, yaw=0.0):
        """A box resting on a surface at height z0, with seeded jitter of position and yaw."""
        cx += rng.uniform(-0.03, 0.03)
        cy += rng.uniform(-0.03, 0.03)
        yaw += rng.uniform(-8.0, 8.0)
        m = b.material(name, color, kind, scale, 1.0)
        b.box((cx - sx / 2, cy - sy / 2, z0 + eps), (cx + sx / 2, cy + sy / 2, z0 + sz), m, yaw_deg=yaw)

    # north wall (y = 4): long desk with clutter, a tall bookcase at the north-east
    table(0.9, 3.25, 2.5, 3.95, 0.75, wood)
    loose_box(1.2, 3.6, 0.75, 0.30, 0.22, 0.18, "desk_box_red", (0.80, 0.25, 0.20), PATTERN_CHECKER, 0.03)
    loose_box(1.75, 3.7, 0.75, 0.40, 0.30, 0.32, "desk_box_blue", (0.20, 0.35, 0.75), PATTERN_NOISE, 0.05, 20)
    loose_box(2.25, 3.55, 0.75, 0.16, 0.16, 0.45, "desk_lamp_post", (0.85, 0.80, 0.30), PATTERN_NOISE, 0.04)
    shelf_mat = b.material("bookcase", (0.70, 0.60, 0.45), PATTERN_WOOD, 0.012, 1.0)
    bx0, bx1, by0, by1 = 3.0, 4.2, 3.6, 3.98
    b.box((bx0, by0, 0), (bx0 + 0.03, by1, 1.9), shelf_mat)
    b.box((bx1 - 0.03, by0, 0), (bx1, by1, 1.9), shelf_mat)
    b.box((bx0 + 0.03 + eps, by1 - 0.02, 0), (bx1 - 0.03 - eps, by1 - eps, 1.9), shelf_mat)  # back panel
    for k, hz in enumerate((0.05, 0.5, 0.95, 1.4, 1.87)):
        b.box((bx0 + 0.03 + eps, by0, hz - 0.03), (bx1 - 0.03 - eps, by1 - 0.02 - eps, hz), shelf_mat)
        if hz < 1.8:
            # books / boxes on every shelf, sizes from the seed
            x = bx0 + 0.08
            while x < bx1 - 0.25:
                w = float(rng.uniform(0.08, 0.22))
                hgt = float(rng.uniform(0.15, 0.38))
                col = rng.uniform(0.15, 0.9, 3)
                m = b.material(f"shelf{k}_item", col, int(rng.integers(0, 4)), float(rng.uniform(0.01, 0.05)))
                b.box((x, by0 + 0.04, hz + eps), (x + w, by1 - 0.06, hz + hgt), m)
                x += w + float(rng.uniform(0.03, 0.10))

    # west wall (x = 0): low shelf with boxes on two levels and a pillar bin beside it
    lo_shelf = b.material("low_shelf", (0.30, 0.30, 0.32), PATTERN_NOISE, 0.05, 1.0)
    b.box((0.02, 1.0, 0.0), (0.45, 2.6, 0.45), lo_shelf)
    b.box((0.02, 1.0, 0.90), (0.40, 2.6, 0.94), lo_shelf)
    b.box((0.02, 1.0, 0.45 + eps), (0.40, 1.04, 0.90 - eps), lo_shelf)
    b.box((0.02, 2.56, 0.45 + eps), (0.40, 2.6, 0.90 - eps), lo_shelf)
    loose_box(0.22, 1.35, 0.45, 0.30, 0.30, 0.25, "west_box_green", (0.25, 0.65, 0.30), PATTERN_CHECKER, 0.025)
    loose_box(0.22, 2.0, 0.45, 0.28, 0.40, 0.36, "west_box_white", (0.85, 0.85, 0.80), PATTERN_NOISE, 0.03)
    loose_box(0.20, 1.6, 0.94, 0.25, 0.35, 0.28, "west_top_box", (0.75, 0.45, 0.70), PATTERN_NOISE, 0.04, 15)
    loose_box(0.22, 2.3, 0.94, 0.18, 0.18, 0.55, "west_tall_box", (0.30, 0.70, 0.75), PATTERN_WOOD, 0.01)
    bin_mat = b.material("bin", (0.80, 0.55, 0.15), PATTERN_NOISE, 0.03, 1.0)
    b.prism((0.35, 3.3), 0.22, 0.0, 0.65, 10, bin_mat)
    loose_box(0.45, 0.5, 0.0, 0.55, 0.45, 0.50, "west_floor_crate", (0.55, 0.45, 0.30), PATTERN_WOOD, 0.015, 10)

    # east wall (x = 5): cabinet with objects on it, a table with a rotated box, floor boxes
    cab = b.material("cabinet", (0.65, 0.22, 0.22), PATTERN_NOISE, 0.06, 1.0)
    b.box((4.5, 1.1, 0.0), (4.98, 2.5, 1.0), cab)
    loose_box(4.72, 1.4, 1.0, 0.30, 0.30, 0.30, "east_box_yellow", (0.90, 0.80, 0.25), PATTERN_CHECKER, 0.035)
    loose_box(4.7, 2.05, 1.0, 0.36, 0.25, 0.20, "east_box_gray", (0.50, 0.50, 0.55), PATTERN_NOISE, 0.02, 30)
    b.prism((4.7, 1.75), 0.07, 1.0 + eps, 1.32, 8, b.material("vase", (0.25, 0.45, 0.70), PATTERN_NOISE, 0.02))
    table(4.1, 2.75, 4.95, 3.45, 0.70, b.material("east_table", (0.75, 0.70, 0.60), PATTERN_WOOD, 0.02, 1.0))
    loose_box(4.5, 3.1, 0.70, 0.35, 0.25, 0.22, "east_table_box", (0.35, 0.25, 0.65), PATTERN_NOISE, 0.04, 35)
    loose_box(4.55, 0.55, 0.0, 0.60, 0.50, 0.40, "east_floor_box", (0.40, 0.55, 0.70), PATTERN_CHECKER, 0.05)
    loose_box(4.55, 0.55, 0.40, 0.35, 0.30, 0.30, "east_floor_box2", (0.85, 0.55, 0.35), PATTERN_NOISE, 0.03, 25)

    # south wall (y = 0): a sideboard and a picture on the wall
    sb = b.material("sideboard", (0.45, 0.50, 0.35), PATTERN_WOOD, 0.02, 1.0)
    b.box((1.8, 0.02, 0.0), (3.4, 0.50, 0.85), sb)
    loose_box(2.2, 0.25, 0.85, 0.30, 0.25, 0.25, "south_box", (0.80, 0.35, 0.55), PATTERN_NOISE, 0.03)
    b.box((2.0, 0.005, 1.3), (3.1, 0.03, 2.0), b.material("picture", (0.60, 0.40, 0.65), PATTERN_CHECKER, 0.04))
    # pictures on the west and east walls too (texture-rich targets at eye height)
    b.box((0.005, 1.3, 1.35), (0.03, 2.3, 2.0), b.material("picture_w", (0.35, 0.60, 0.55), PATTERN_NOISE, 0.03))
    b.box((4.97, 1.2, 1.45), (4.995, 2.2, 2.05), b.material("picture_e", (0.70, 0.50, 0.30), PATTERN_CHECKER, 0.05))


def make_intrinsics(size: str) -> dict:
    """Intrinsics of a size: fx = fy = 525·W/640 (Kinect-like ~63° horizontal FOV), centre principal point."""
    cfg = _size_cfg(size)
    w, h = cfg["width"], cfg["height"]
    f = 525.0 * w / 640.0
    return dict(fx=f, fy=f, cx=(w - 1) / 2.0, cy=(h - 1) / 2.0, width=w, height=h, depth_scale=DEPTH_SCALE)


def _size_cfg(size: str) -> dict:
    if size not in SIZES:
        raise ValueError(f"size: expected one of {', '.join(SIZES)}, got {size!r}")
    return SIZES[size]


def look_at_c2w(eye: np.ndarray, target: np.ndarray, roll_rad: float = 0.0) -> np.ndarray:
    """Camera-to-world (4,4) of an OpenCV camera at ``eye`` looking at ``target`` with world z up
    (image y points down in the world) and an extra roll about the viewing axis."""
    f = target - eye
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    r, d = c * r + s * d, -s * r + c * d
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = r, d, f, eye
    return T


def _frame_count(size: str, frames) -> int:
    """Frames of a size's sequence: its default (``frames`` None) or ``frames`` (an integer >= 1)."""
    cfg = _size_cfg(size)
    if frames is None:
        return int(cfg["frames"])
    if isinstance(frames, bool) or not isinstance(frames, (int, np.integer)) or frames < 1:
        raise ValueError(f"frames: expected a positive integer or None, got {frames!r}")
    return int(frames)


def make_trajectory(size: str, frames: int | None = None) -> np.ndarray:
    """(N,4,4) float64 camera-to-world poses of a size (see the module docstring); ``frames``: N other
    than the size's default (the same path, cut short or continued periodically)."""
    cfg = _size_cfg(size)
    n, period = _frame_count(size, frames), cfg["period_frames"]
    A, B, yaw = cfg["A"], cfg["B"], math.radians(cfg["yaw"])
    poses = np.empty((n, 4, 4))
    for i in range(n):
        s = i / period                              # lobe 1 (west): s in [0, .5), lobe 2 (east): [.5, 1)
        w = 2 * math.pi * s
        eye = np.array([CENTER[0] - A * math.sin(w), CENTER[1] + B * math.sin(2 * w),
                        1.40 + 0.08 * math.sin(3 * w)])
        theta = math.pi / 2 + yaw * math.sin(w)     # gaze azimuth: north at the crossing, west / east
        gaze = np.array([math.cos(theta), math.sin(theta), -0.38 + 0.12 * math.sin(2 * w)])
        poses[i] = look_at_c2w(eye, eye + gaze, math.radians(4.0) * math.sin(2 * w))
    return poses


def make_scene(size: str = "small", seed: int = 0, frames: int | None = None) -> SyntheticScene:
    """Build the room mesh, materials, intrinsics and trajectory of ``size`` ("tiny"|"small"|"bench");
    ``frames``: trajectory length other than the size's default (see ``make_trajectory``)."""
    _size_cfg(size)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected a non-negative integer, got {seed!r}")
    n = _frame_count(size, frames)
    rng = np.random.default_rng(int(seed))
    b = _MeshBuilder(rng)
    _furniture(b)
    c2w = make_trajectory(size, n)
    return SyntheticScene(
        vertices=np.concatenate(b.verts).astype(np.float32),
        faces=np.concatenate(b.faces).astype(np.int32),
        face_material=np.concatenate(b.face_mat).astype(np.int32),
        material_color_a=np.asarray(b.mat_a, np.float32),
        material_color_b=np.asarray(b.mat_b, np.float32),
        material_params=np.asarray(b.mat_p, np.float32),
        intrinsics=make_intrinsics(size),
        c2w=c2w,
        timestamps=np.arange(n, dtype=np.float64) / FPS,
        boxes=np.asarray(b.boxes, np.float64),
        size=size,
        seed=int(seed),
        material_names=list(b.mat_names),
    )


def distance_to_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P,) distance in metres from each point (P,3) to the nearest solid box (K,7) (0 inside one)."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    best = np.full(len(points), np.inf)
    for cx, cy, cz, hx, hy, hz, yaw in boxes:
        p = points - [cx, cy, cz]
        c, s = math.cos(yaw), math.sin(yaw)
        local = np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1], p[:, 2]], 1)
        q = np.maximum(np.abs(local) - [hx, hy, hz], 0.0)
        best = np.minimum(best, np.linalg.norm(q, axis=1))
    return best
