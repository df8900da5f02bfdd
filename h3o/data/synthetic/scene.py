"""Procedural street scenes made of analytic primitives.

A scene is a road layout (a flat ground plane z = 0 split into classed regions, raised sidewalk slabs
with kerbs) plus a list of solids: yaw-oriented boxes, vertical cylinders and axis-aligned ellipsoids.
Everything is generated in a *road frame* (road centre line along x_r) and moved into the ego frame
(x forward, y left, z up, origin on the ground under the ego car).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

BOX, CYL, ELL = 0, 1, 2
"""Primitive kinds. box: centre, half sizes, yaw; cyl: centre (x, y, z_mid), half = (r, r, half height);
ell: centre, half = radii (axis-aligned)."""

# Occ3D-nuScenes ids
OTHERS, BARRIER, BICYCLE, BUS, CAR, CONSTRUCTION, MOTORCYCLE, PEDESTRIAN, CONE, TRAILER, TRUCK = range(11)
DRIVEABLE, OTHER_FLAT, SIDEWALK, TERRAIN, MANMADE, VEGETATION = range(11, 17)

# texture ids (see shading.py)
T_PLAIN, T_VEHICLE, T_GLASS, T_FACADE, T_FOLIAGE, T_BARK, T_STRIPES, T_PAVING, T_BUS = range(9)

EGO_BOX = (-1.6, 4.6, -1.5, 1.5)
"""Ego-frame footprint (x0, x1, y0, y1) kept free of objects: the ego car sits here."""


@dataclass
class Ground:
    """The ground plane z = 0: region classes and markings, in the road frame."""

    yaw: float
    """Road-frame x axis direction in the ego frame (rad)."""
    ego_y: float
    """Ego position across the road (road-frame y)."""
    half_width: float
    """Half width of the main carriageway (m)."""
    lane_width: float
    sidewalk: float
    """Sidewalk width (m)."""
    median: float
    """Half width of a flat median strip (other_flat) on the centre line; 0 = none."""
    cross_x: float
    """Road-frame x of a crossing road; nan = none."""
    cross_half: float
    zebra_x: list
    """Road-frame x positions of zebra crossings."""
    beyond: tuple
    """Class of the flat ground behind the sidewalks on the left and right: TERRAIN or OTHER_FLAT."""
    tint: np.ndarray
    """(3,) asphalt colour."""

    def to_road(self, x, y):
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return c * x + s * y, -s * x + c * y + self.ego_y

    def regions(self, x, y):
        """Class id and marking id (0 none, 1 lane paint, 2 zebra) of ground points (ego frame)."""
        xr, yr = self.to_road(x, y)
        road = np.abs(yr) < self.half_width
        cross = np.zeros_like(road)
        if np.isfinite(self.cross_x):
            cross = np.abs(xr - self.cross_x) < self.cross_half
        walk = ~road & (np.abs(yr) < self.half_width + self.sidewalk)
        if np.isfinite(self.cross_x):
            walk |= ~cross & ~road & (np.abs(xr - self.cross_x) < self.cross_half + self.sidewalk)
        cls = np.where(yr > 0, self.beyond[0], self.beyond[1]).astype(np.uint8)
        cls[walk] = SIDEWALK
        drive = road | cross
        cls[drive] = DRIVEABLE
        if self.median > 0:
            cls[road & ~cross & (np.abs(yr) < self.median)] = OTHER_FLAT
        mark = np.zeros(x.shape, np.uint8)
        # lane lines: dashed between lanes, solid at the centre
        lane_pos = np.mod(np.abs(yr) - max(self.median, 0.0), self.lane_width)
        on_line = (np.minimum(lane_pos, self.lane_width - lane_pos) < 0.08) & road & ~cross
        dashed = np.mod(xr, 9.0) < 3.0
        centre = np.abs(np.abs(yr) - max(self.median, 0.0)) < 0.1
        inner = np.abs(yr) < self.half_width - 0.4
        mark[on_line & inner & (dashed | centre)] = 1
        for zx in self.zebra_x:
            zebra = road & (np.abs(xr - zx) < 1.5) & (np.mod(yr, 1.0) < 0.5)
            mark[zebra] = 2
        return cls, mark


class PrimitiveList:
    """Accumulates primitives while a scene is built; ``arrays()`` gives struct-of-arrays."""

    def __init__(self):
        self.rows: list[tuple] = []
        self.n_obj = 0

    def new_object(self) -> int:
        self.n_obj += 1
        return self.n_obj

    def add(self, kind, centre, half, yaw, cls, obj, tex, colour):
        self.rows.append((kind, tuple(centre), tuple(half), float(yaw), cls, obj, tex, tuple(colour)))

    def arrays(self) -> dict:
        r = self.rows
        return {
            "kind": np.array([x[0] for x in r], np.int8),
            "centre": np.array([x[1] for x in r], np.float64).reshape(-1, 3),
            "half": np.array([x[2] for x in r], np.float64).reshape(-1, 3),
            "yaw": np.array([x[3] for x in r], np.float64),
            "cls": np.array([x[4] for x in r], np.uint8),
            "obj": np.array([x[5] for x in r], np.int32),
            "tex": np.array([x[6] for x in r], np.int8),
            "colour": np.array([x[7] for x in r], np.float32).reshape(-1, 3),
        }


@dataclass
class Scene:
    """A generated scene in the ego frame."""

    ground: Ground
    prims: dict
    """Struct of arrays (see ``PrimitiveList.arrays``), P primitives."""
    sun: np.ndarray
    """(3,) unit vector towards the sun (ego frame)."""
    sky: np.ndarray
    """(2, 3) sky colours at the horizon and the zenith."""


def _rot(yaw, x, y):
    c, s = np.cos(yaw), np.sin(yaw)
    return c * x - s * y, s * x + c * y


class _Builder:
    """Places objects in the road frame, rejecting overlaps and the ego footprint."""

    def __init__(self, rng: np.random.Generator, ground: Ground, extent: float):
        self.rng = rng
        self.g = ground
        self.extent = extent
        self.p = PrimitiveList()
        self.discs: list[tuple[float, float, float]] = []  # road-frame (x, y, r) footprints

    def to_ego(self, xr, yr):
        # inverse of Ground.to_road (a rotation by -yaw after the shift): the shift back, then +yaw
        return _rot(self.g.yaw, xr, yr - self.g.ego_y)

    def free(self, xr, yr, r) -> bool:
        x, y = self.to_ego(xr, yr)
        if max(abs(x), abs(y)) > self.extent:
            return False
        x0, x1, y0, y1 = EGO_BOX
        dx = max(x0 - x, 0.0, x - x1)
        dy = max(y0 - y, 0.0, y - y1)
        if dx * dx + dy * dy < r * r:
            return False
        for (a, b, q) in self.discs:
            if (a - xr) ** 2 + (b - yr) ** 2 < (q + r) ** 2:
                return False
        return True

    def colour(self, base, spread=0.08):
        c = np.asarray(base, np.float64) * (1.0 + self.rng.uniform(-spread, spread))
        return np.clip(c + self.rng.uniform(-spread, spread, 3) * 0.5, 0.02, 1.0)

    def box(self, xr, yr, z0, length, width, height, yaw_r, cls, obj, tex, colour):
        """An oriented box standing on z0, given in the road frame."""
        x, y = self.to_ego(xr, yr)
        self.p.add(BOX, (x, y, z0 + height / 2), (length / 2, width / 2, height / 2), yaw_r + self.g.yaw,
                   cls, obj, tex, colour)

    def cyl(self, xr, yr, z0, r, height, cls, obj, tex, colour):
        x, y = self.to_ego(xr, yr)
        self.p.add(CYL, (x, y, z0 + height / 2), (r, r, height / 2), 0.0, cls, obj, tex, colour)

    def ell(self, xr, yr, z, rx, ry, rz, cls, obj, tex, colour):
        x, y = self.to_ego(xr, yr)
        self.p.add(ELL, (x, y, z), (rx, ry, rz), 0.0, cls, obj, tex, colour)

    def claim(self, xr, yr, r):
        self.discs.append((xr, yr, r))


VEHICLE_MIX = [(CAR, 0.55), (TRUCK, 0.12), (BUS, 0.07), (TRAILER, 0.05), (CONSTRUCTION, 0.05),
               (MOTORCYCLE, 0.08), (BICYCLE, 0.08)]
CAR_PAINT = [(0.75, 0.75, 0.78), (0.1, 0.1, 0.12), (0.6, 0.08, 0.06), (0.12, 0.22, 0.5), (0.85, 0.85, 0.82),
             (0.45, 0.47, 0.5), (0.2, 0.35, 0.25), (0.7, 0.55, 0.2)]


def _rider(b: _Builder, xr, yr, z0, obj, cls):
    rng = b.rng
    b.cyl(xr, yr, z0, 0.22, rng.uniform(0.55, 0.75), cls, obj, T_PLAIN, b.colour((0.25, 0.25, 0.35), 0.3))


def add_vehicle(b: _Builder, cls, xr, yr, heading) -> bool:
    """One vehicle of class ``cls`` centred at (xr, yr) with road-frame heading; False if no room."""
    rng = b.rng
    if cls == CAR:
        L, W, H = rng.uniform(3.8, 5.0), rng.uniform(1.7, 2.0), rng.uniform(1.4, 1.8)
    elif cls == TRUCK:
        L, W, H = rng.uniform(6.0, 10.0), rng.uniform(2.3, 2.6), rng.uniform(2.8, 3.8)
    elif cls == BUS:
        L, W, H = rng.uniform(10.0, 13.0), rng.uniform(2.5, 2.6), rng.uniform(3.0, 3.4)
    elif cls == TRAILER:
        L, W, H = rng.uniform(11.0, 16.0), 2.5, rng.uniform(3.4, 4.0)
    elif cls == CONSTRUCTION:
        L, W, H = rng.uniform(5.0, 8.0), rng.uniform(2.4, 3.0), rng.uniform(3.0, 3.8)
    elif cls == MOTORCYCLE:
        L, W, H = rng.uniform(1.9, 2.3), rng.uniform(0.7, 0.9), rng.uniform(1.0, 1.25)
    else:  # bicycle
        L, W, H = rng.uniform(1.6, 1.9), rng.uniform(0.45, 0.6), rng.uniform(0.95, 1.1)
    r = 0.5 * np.hypot(L, W)
    if not b.free(xr, yr, r):
        return False
    b.claim(xr, yr, r)
    obj = b.p.new_object()
    c, s = np.cos(heading), np.sin(heading)

    def at(f):  # point f metres ahead of the centre along the heading
        return xr + c * f, yr + s * f

    if cls == CAR:
        paint = b.colour(CAR_PAINT[rng.integers(len(CAR_PAINT))], 0.05)
        hb = H * rng.uniform(0.5, 0.6)
        b.box(xr, yr, 0.0, L, W, hb, heading, CAR, obj, T_VEHICLE, paint)
        lc = L * rng.uniform(0.45, 0.6)
        b.box(*at(-0.08 * L), hb, lc, W * 0.9, H - hb, heading, CAR, obj, T_GLASS, paint)
    elif cls in (TRUCK, TRAILER):
        cab = 2.2
        paint = b.colour(CAR_PAINT[rng.integers(len(CAR_PAINT))], 0.05)
        box_len = L - cab - 0.3
        b.box(*at(L / 2 - cab / 2), 0.0, cab, W, H * 0.8, heading, TRUCK, obj, T_GLASS, paint)
        cargo_cls = TRAILER if cls == TRAILER else TRUCK
        cargo = b.colour((0.85, 0.85, 0.85) if rng.random() < 0.5 else paint, 0.1)
        b.box(*at(-L / 2 + box_len / 2), 0.0 if cls == TRUCK else 0.5, box_len, W, H if cls == TRUCK else H - 0.5,
              heading, cargo_cls, obj, T_PLAIN, cargo)
    elif cls == BUS:
        b.box(xr, yr, 0.0, L, W, H, heading, BUS, obj, T_BUS, b.colour((0.9, 0.75, 0.2) if rng.random() < 0.5
                                                                          else (0.2, 0.4, 0.75), 0.08))
    elif cls == CONSTRUCTION:
        yellow = b.colour((0.9, 0.65, 0.05), 0.06)
        b.box(xr, yr, 0.0, L, W, H * 0.45, heading, CONSTRUCTION, obj, T_VEHICLE, yellow)
        b.box(*at(-L * 0.15), H * 0.45, L * 0.35, W * 0.8, H * 0.55, heading, CONSTRUCTION, obj, T_GLASS, yellow)
        b.box(*at(L * 0.3), H * 0.5, L * 0.5, 0.4, 0.4, heading, CONSTRUCTION, obj, T_PLAIN, yellow)
    else:
        paint = b.colour(CAR_PAINT[rng.integers(len(CAR_PAINT))], 0.1)
        b.box(xr, yr, 0.0, L, W, H * 0.7, heading, cls, obj, T_VEHICLE, paint)
        if rng.random() < 0.8:
            _rider(b, xr, yr, H * 0.55, obj, cls)
            b.ell(xr, yr, H * 0.55 + 0.85, 0.13, 0.13, 0.15, cls, obj, T_PLAIN, b.colour((0.3, 0.3, 0.3), 0.3))
    return True


def add_pedestrian(b: _Builder, xr, yr) -> bool:
    rng = b.rng
    if not b.free(xr, yr, 0.35):
        return False
    b.claim(xr, yr, 0.35)
    obj = b.p.new_object()
    h = rng.uniform(1.45, 1.9)
    rad = rng.uniform(0.18, 0.28)
    cloth = b.colour((rng.uniform(0.1, 0.8), rng.uniform(0.1, 0.6), rng.uniform(0.1, 0.7)), 0.1)
    b.cyl(xr, yr, 0.0, rad, h - 0.24, PEDESTRIAN, obj, T_PLAIN, cloth)
    b.ell(xr, yr, h - 0.12, 0.11, 0.11, 0.12, PEDESTRIAN, obj, T_PLAIN, b.colour((0.8, 0.6, 0.45), 0.2))
    return True


def add_tree(b: _Builder, xr, yr, big: float = 1.0) -> bool:
    rng = b.rng
    rc = rng.uniform(1.2, 3.2) * big
    if not b.free(xr, yr, max(0.4, rc * 0.5)):
        return False
    b.claim(xr, yr, max(0.4, rc * 0.5))
    obj = b.p.new_object()
    trunk_h = rng.uniform(1.8, 3.5)
    b.cyl(xr, yr, 0.0, rng.uniform(0.12, 0.3), trunk_h + 0.5, VEGETATION, obj, T_BARK,
          b.colour((0.35, 0.25, 0.15), 0.15))
    rz = rc * rng.uniform(0.8, 1.5)
    b.ell(xr, yr, trunk_h + rz * 0.8, rc, rc * rng.uniform(0.85, 1.15), rz, VEGETATION, obj, T_FOLIAGE,
          b.colour((0.2, 0.45, 0.15), 0.2))
    return True


def add_pole(b: _Builder, xr, yr, kind: str, face: float) -> bool:
    rng = b.rng
    if not b.free(xr, yr, 0.3):
        return False
    b.claim(xr, yr, 0.3)
    obj = b.p.new_object()
    grey = b.colour((0.45, 0.45, 0.47), 0.1)
    if kind == "light":
        h = rng.uniform(6.0, 9.0)
        b.cyl(xr, yr, 0.0, rng.uniform(0.08, 0.14), h, MANMADE, obj, T_PLAIN, grey)
        dx, dy = np.cos(face) * 0.9, np.sin(face) * 0.9
        b.box(xr + dx, yr + dy, h - 0.3, 1.8, 0.3, 0.25, face, MANMADE, obj, T_PLAIN, grey)
    else:
        h = rng.uniform(2.3, 3.2)
        b.cyl(xr, yr, 0.0, rng.uniform(0.04, 0.07), h, MANMADE, obj, T_PLAIN, grey)
        plate = b.colour([(0.8, 0.1, 0.1), (0.1, 0.3, 0.7), (0.9, 0.9, 0.9), (0.1, 0.5, 0.2)][rng.integers(4)], 0.05)
        if kind == "traffic_light":
            b.box(xr, yr, h, 0.35, 0.35, 1.0, face, MANMADE, obj, T_PLAIN, (0.08, 0.08, 0.08))
        else:
            w = rng.uniform(0.5, 0.9)
            b.box(xr, yr, h - w, 0.06, w, w, face + np.pi / 2, MANMADE, obj, T_PLAIN, plate)
    return True


def add_misc(b: _Builder, xr, yr, yaw) -> bool:
    rng = b.rng
    kind = rng.integers(3)
    r = 0.9 if kind == 2 else 0.5
    if not b.free(xr, yr, r):
        return False
    b.claim(xr, yr, r)
    obj = b.p.new_object()
    col = b.colour([(0.2, 0.35, 0.2), (0.5, 0.4, 0.3), (0.3, 0.3, 0.35)][kind], 0.2)
    if kind == 0:  # bin
        b.cyl(xr, yr, 0.0, rng.uniform(0.25, 0.4), rng.uniform(0.8, 1.1), OTHERS, obj, T_PLAIN, col)
    elif kind == 1:  # crate / electrical cabinet
        b.box(xr, yr, 0.0, rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.8), rng.uniform(0.6, 1.6), yaw, OTHERS, obj,
              T_PLAIN, col)
    else:  # bench
        b.box(xr, yr, 0.0, rng.uniform(1.4, 1.9), 0.5, 0.5, yaw, OTHERS, obj, T_PLAIN, col)
    return True


def add_building_row(b: _Builder, side: int, y_front: float, x0: float, x1: float, gaps_at: list):
    """Buildings with varied widths and heights along road-frame x in [x0, x1] behind y_front."""
    rng = b.rng
    x = x0 + rng.uniform(0, 4)
    while x < x1:
        length = rng.uniform(6.0, 24.0)
        xm = x + length / 2
        if any(abs(xm - g) < length / 2 + h for g, h in gaps_at):
            x += length + 2.0
            continue
        depth = rng.uniform(8.0, 16.0)
        setback = rng.uniform(0.0, 3.0)
        height = rng.uniform(4.0, 22.0)
        yc = side * (y_front + setback + depth / 2)
        obj = b.p.new_object()
        wall = b.colour([(0.7, 0.65, 0.58), (0.55, 0.35, 0.28), (0.8, 0.8, 0.78), (0.45, 0.45, 0.5)][rng.integers(4)],
                        0.1)
        b.box(xm, yc, 0.0, length, depth, height, 0.0, MANMADE, obj, T_FACADE, wall)
        if rng.random() < 0.25:  # a low wall or fence in front of the gap that follows
            gap = rng.uniform(2.0, 6.0)
            b.box(x + length + gap / 2, side * (y_front + 0.3), 0.0, gap, 0.25, rng.uniform(1.0, 2.2), 0.0, MANMADE,
                  b.p.new_object(), T_PAVING, b.colour((0.6, 0.6, 0.6), 0.1))
            x += gap
        x += length + rng.uniform(0.0, 5.0)


@dataclass
class _Street:
    """The layout of a sampled street: lanes, median, sidewalks, an optional crossing road."""

    lanes: int
    lane_w: float
    median: float
    half: float
    side_w: float
    cross: bool
    cross_x: float
    far: float


def _sample_ground(rng: np.random.Generator, extent: float) -> tuple[Ground, _Street]:
    """The street's ground plan: lanes, median, sidewalk width, a crossing road and zebra crossings."""
    lanes = int(rng.integers(1, 3))
    lane_w = rng.uniform(3.0, 3.7)
    median = rng.uniform(0.6, 2.0) if rng.random() < 0.25 else 0.0
    half = lanes * lane_w + median
    side_w = rng.uniform(2.0, 4.5)
    cross = rng.random() < 0.45
    cross_x = rng.uniform(-extent * 0.8, extent * 0.8) if cross else np.nan
    if cross and abs(cross_x) < 8:
        cross_x = np.sign(cross_x + 1e-9) * 8.0 + cross_x
    ego_lane = int(rng.integers(lanes))
    ground = Ground(
        yaw=rng.uniform(-0.08, 0.08),
        ego_y=-(median + (ego_lane + 0.5) * lane_w) + rng.uniform(-0.3, 0.3),
        half_width=half, lane_width=lane_w, sidewalk=side_w, median=median,
        cross_x=cross_x, cross_half=rng.uniform(4.0, 8.0),
        zebra_x=[x for x in [cross_x - 0.0, rng.uniform(-extent, extent)] if np.isfinite(x) and rng.random() < 0.7],
        beyond=(TERRAIN if rng.random() < 0.5 else OTHER_FLAT, TERRAIN if rng.random() < 0.5 else OTHER_FLAT),
        tint=np.clip(np.array([0.33, 0.33, 0.35]) * rng.uniform(0.7, 1.2), 0, 1),
    )
    if cross:  # zebra crossings sit just outside the crossing road
        ground.zebra_x = [cross_x - ground.cross_half - 1.6, cross_x + ground.cross_half + 1.6][: int(rng.integers(1, 3))]
    return ground, _Street(lanes, lane_w, median, half, side_w, cross, cross_x, extent + 20.0)


def _add_sidewalks(b: _Builder, st: _Street, ground: Ground, kerb: float) -> None:
    """Sidewalk slabs (kerbs) on both sides, split into short pieces so that each covers little of an image."""
    far, half, side_w, cross, cross_x = st.far, st.half, st.side_w, st.cross, st.cross_x
    paving = b.colour((0.62, 0.6, 0.57), 0.08)
    for side in (-1, 1):
        xs = np.arange(-far, far, 10.0)
        for x in xs:
            xe = x + 10.0
            if cross and x < cross_x + ground.cross_half and xe > cross_x - ground.cross_half:
                for a, e in [(x, cross_x - ground.cross_half), (cross_x + ground.cross_half, xe)]:
                    if e - a > 0.1:
                        b.box((a + e) / 2, side * (half + side_w / 2), 0.0, e - a, side_w, kerb, 0.0, SIDEWALK, 0,
                              T_PAVING, paving)
                continue
            b.box(x + 5.0, side * (half + side_w / 2), 0.0, 10.0, side_w, kerb, 0.0, SIDEWALK, 0, T_PAVING, paving)
        if cross:
            for dx in (-1, 1):
                xc = cross_x + dx * (ground.cross_half + side_w / 2)
                for y in np.arange(half + side_w, far, 10.0):
                    b.box(xc, side * (y + 5.0), 0.0, side_w, 10.0, kerb, 0.0, SIDEWALK, 0, T_PAVING, paving)


def _add_roadsides(b: _Builder, st: _Street, ground: Ground) -> None:
    """The two roadsides (a row of buildings, or a park with trees), their street furniture and people,
    and traffic lights at a crossing."""
    rng, far, half, side_w, cross, cross_x = b.rng, st.far, st.half, st.side_w, st.cross, st.cross_x
    gaps = [(cross_x, ground.cross_half)] if cross else []
    front = half + side_w
    for side in (1, -1):
        if rng.random() < 0.7:
            add_building_row(b, side, front + rng.uniform(0.0, 4.0), -far, far, gaps)
        else:
            for _ in range(int(rng.integers(4, 14))):
                add_tree(b, rng.uniform(-far, far), side * rng.uniform(front + 1.0, front + 18.0), 1.3)
            for _ in range(int(rng.integers(0, 8))):
                xr, yr = rng.uniform(-far, far), side * rng.uniform(front + 1.0, front + 14.0)
                r = rng.uniform(0.5, 1.4)
                if b.free(xr, yr, r):
                    b.claim(xr, yr, r)
                    b.ell(xr, yr, r * 0.6, r, r * rng.uniform(0.8, 1.5), r * 0.6, VEGETATION, b.p.new_object(),
                          T_FOLIAGE, b.colour((0.25, 0.45, 0.18), 0.2))
            if rng.random() < 0.5:  # a hedge along the sidewalk
                b.box(rng.uniform(-10, 10), side * (front + 0.6), 0.0, rng.uniform(8, 30), 0.8, rng.uniform(0.8, 1.6),
                      0.0, VEGETATION, b.p.new_object(), T_FOLIAGE, b.colour((0.18, 0.4, 0.15), 0.15))
        # street furniture on the sidewalk
        walk_y = side * (half + side_w * rng.uniform(0.6, 0.85))
        for x in np.arange(-far + rng.uniform(0, 20), far, rng.uniform(14.0, 30.0)):
            add_pole(b, x, walk_y, "light", np.pi / 2 * -side)
        for _ in range(int(rng.integers(0, 5))):
            add_tree(b, rng.uniform(-far, far), side * (half + side_w * 0.75))
        for _ in range(int(rng.integers(0, 4))):
            add_pole(b, rng.uniform(-far, far), side * (half + side_w * 0.3), "sign", rng.uniform(-np.pi, np.pi))
        for _ in range(int(rng.integers(0, 4))):
            add_misc(b, rng.uniform(-far, far), side * (half + side_w * rng.uniform(0.3, 0.9)), 0.0)
        for _ in range(int(rng.integers(0, 10))):
            add_pedestrian(b, rng.uniform(-far, far), side * (half + side_w * rng.uniform(0.15, 0.85)))
    if cross:
        for dx in (-1, 1):
            for dy in (-1, 1):
                if rng.random() < 0.6:
                    add_pole(b, cross_x + dx * (ground.cross_half + 0.5), dy * (half + 0.5), "traffic_light", 0.0)


def _add_traffic(b: _Builder, st: _Street, ground: Ground) -> None:
    """Moving traffic in every lane, cars parked along the kerbs, traffic on the crossing road, people on the zebras."""
    rng, far, half, lanes, lane_w, median, cross, cross_x = b.rng, st.far, st.half, st.lanes, st.lane_w, st.median, st.cross, st.cross_x
    density = rng.uniform(0.3, 1.0)
    classes = [c for c, _ in VEHICLE_MIX]
    probs = np.array([p for _, p in VEHICLE_MIX])
    for lane in range(2 * lanes):
        direction = 1 if lane < lanes else -1  # right-hand traffic: +x lanes have y < 0
        k = lane if lane < lanes else lane - lanes
        yl = -direction * (median + (k + 0.5) * lane_w)
        x = -far + rng.uniform(0, 10)
        while x < far:
            cls = classes[rng.choice(len(classes), p=probs)]
            if rng.random() < density * 0.6:
                jitter = rng.uniform(-0.3, 0.3)
                add_vehicle(b, cls, x, yl + jitter, (0.0 if direction > 0 else np.pi) + rng.uniform(-0.06, 0.06))
            x += rng.uniform(7.0, 18.0)
    for side in (-1, 1):  # parked along the kerb
        if rng.random() < 0.7:
            for x in np.arange(-far, far, rng.uniform(5.5, 9.0)):
                if rng.random() < density:
                    cls = CAR if rng.random() < 0.85 else [TRUCK, TRAILER, MOTORCYCLE, BICYCLE][rng.integers(4)]
                    add_vehicle(b, cls, x, side * (half - 1.2), (0.0 if side < 0 else np.pi) + rng.uniform(-0.1, 0.1))
    if cross:
        for _ in range(int(rng.integers(0, 5))):
            cls = classes[rng.choice(len(classes), p=probs)]
            d = 1 if rng.random() < 0.5 else -1
            add_vehicle(b, cls, cross_x - d * ground.cross_half * 0.5, rng.uniform(-far, far),
                        d * np.pi / 2 + rng.uniform(-0.05, 0.05))
    for zx in ground.zebra_x:  # people crossing
        for _ in range(int(rng.integers(0, 5))):
            add_pedestrian(b, zx + rng.uniform(-1.2, 1.2), rng.uniform(-half, half))


def _add_roadworks(b: _Builder, st: _Street) -> None:
    """Road works: cones in a lane (often beside a construction vehicle), and a row of barriers."""
    rng, far, half, lanes, lane_w = b.rng, st.far, st.half, st.lanes, st.lane_w
    if rng.random() < 0.5:
        xs = rng.uniform(-far * 0.8, far * 0.8)
        yl = -(rng.integers(-lanes, lanes) + 0.5) * lane_w
        if rng.random() < 0.5:
            add_vehicle(b, CONSTRUCTION, xs + 6.0, yl, 0.0)
        n = int(rng.integers(3, 10))
        for i in range(n):
            xr, yr = xs + i * rng.uniform(1.5, 3.0), yl + lane_w * 0.45 * (1 if i % 2 else -1) * (rng.random() < 0.3)
            if b.free(xr, yr, 0.25):
                b.claim(xr, yr, 0.25)
                b.cyl(xr, yr, 0.0, rng.uniform(0.12, 0.2), rng.uniform(0.5, 0.9), CONE, b.p.new_object(), T_STRIPES,
                      b.colour((0.95, 0.4, 0.05), 0.05))
    if rng.random() < 0.5:
        xs = rng.uniform(-far * 0.8, far * 0.8)
        side = 1 if rng.random() < 0.5 else -1
        yb = side * (half - rng.uniform(0.3, 1.5))
        for i in range(int(rng.integers(2, 8))):
            L = rng.uniform(1.5, 2.5)
            xr = xs + i * (L + 0.1)
            if b.free(xr, yb, L / 2):
                b.claim(xr, yb, L / 2)
                b.box(xr, yb, 0.0, L, rng.uniform(0.4, 0.6), rng.uniform(0.8, 1.1), 0.0, BARRIER, b.p.new_object(),
                      T_STRIPES, b.colour((0.85, 0.85, 0.8) if rng.random() < 0.5 else (0.9, 0.3, 0.1), 0.05))


def sample_scene(rng: np.random.Generator, extent: float) -> Scene:
    """A random street scene covering the square |x|, |y| <= ``extent`` (ego frame) and beyond."""
    ground, st = _sample_ground(rng, extent)
    b = _Builder(rng, ground, extent + 20.0)
    kerb = rng.uniform(0.1, 0.18)
    _add_sidewalks(b, st, ground, kerb)
    _add_roadsides(b, st, ground)
    _add_traffic(b, st, ground)
    _add_roadworks(b, st)
    elev = rng.uniform(0.3, 1.2)
    az = rng.uniform(-np.pi, np.pi)
    sun = np.array([np.cos(az) * np.cos(elev), np.sin(az) * np.cos(elev), np.sin(elev)])
    sky = np.array([[0.75, 0.82, 0.9], [0.35, 0.55, 0.85]]) * rng.uniform(0.85, 1.1)
    return Scene(ground=ground, prims=b.p.arrays(), sun=sun, sky=np.clip(sky, 0, 1))
