"""Synthetic off-road LiDAR sequence with exact ground truth (the embedded demo data).

A seeded off-road scene (undulating ground with grass, mud, puddle and concrete patches; trees,
bushes, poles, a fence, barriers, logs, rubble, people and a parked vehicle) is ray cast with
Open3D's ``RaycastingScene`` by an Ouster-like 64x2048 sensor moving along a smooth path.
Intensity follows the LiDAR equation with a near-range model that differs from the packaged
profile's default, so calibration code has something real to recover:

    raw = C * eta(R) * rho * |n . r_hat| / R^2 * (1 + noise * N(0, 1)), rounded, clipped to 0..65535

The output is a SemanticKITTI-layout sequence (RELLIS-3D raw ids, intensity stored as raw/65535,
organised column-major) plus per-point reflectivity and normals and ``demo_truth.json``.

``DemoConfig(sensor="vlp-32c")`` renders the same scene (same seed: same geometry and poses)
as a second, Velodyne-like sensor: its 32 beams, and a vendor-style 8-bit intensity with its
own near-range curve, incidence response and only partly compensated range falloff::

    i = round(255 * (g * rho * |n . r_hat|^gamma_v * eta_v(R) * min(1, R_ref / R)^p)^s * (1 + noise)), 0..255

so cross-sensor transfer can be measured with ground truth on both sensors.
"""

from __future__ import annotations

import io
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from .core.atomic import atomic_write_bytes, atomic_write_text
from .core.errors import AnnotatorError
from .core.labels import pack_labels, write_labels
from .core.sensors import NearRangeModel, SensorProfile, load_profile
from .io import format_poses

GRASS, TREE, POLE, VEHICLE, LOG, PERSON, FENCE, BUSH = 3, 4, 5, 8, 15, 17, 18, 19
CONCRETE, BARRIER, PUDDLE, MUD, RUBBLE = 23, 27, 31, 33, 34
CLASS_NAMES = {GRASS: "grass", TREE: "tree", POLE: "pole", VEHICLE: "vehicle", LOG: "log",
               PERSON: "person", FENCE: "fence", BUSH: "bush", CONCRETE: "concrete",
               BARRIER: "barrier", PUDDLE: "puddle", MUD: "mud", RUBBLE: "rubble"}
DEFAULT_REFLECTIVITY = {GRASS: 0.25, TREE: 0.30, POLE: 0.55, VEHICLE: 0.62, LOG: 0.20,
                        PERSON: 0.38, FENCE: 0.48, BUSH: 0.22, CONCRETE: 0.45, BARRIER: 0.70,
                        PUDDLE: 0.05, MUD: 0.12, RUBBLE: 0.35}
GROUND_CLASSES = (GRASS, CONCRETE, PUDDLE, MUD)  # sorted (searchsorted); instance id 0
# The urban scene (``DemoConfig(scene="urban")``) is labelled in SemanticKITTI raw ids, which share
# no id with the RELLIS-3D ones above.
CAR, WALKER, ROAD, PARKING, SIDEWALK, BUILDING, RAILING = 10, 30, 40, 44, 48, 50, 51
VEGETATION, TRUNK, TERRAIN, POST, SIGN = 70, 71, 72, 80, 81
URBAN_CLASS_NAMES = {CAR: "car", WALKER: "person", ROAD: "road", PARKING: "parking", SIDEWALK: "sidewalk",
                     BUILDING: "building", RAILING: "fence", VEGETATION: "vegetation", TRUNK: "trunk",
                     TERRAIN: "terrain", POST: "pole", SIGN: "traffic-sign"}
URBAN_REFLECTIVITY = {CAR: 0.60, WALKER: 0.38, ROAD: 0.12, PARKING: 0.16, SIDEWALK: 0.32, BUILDING: 0.42,
                      RAILING: 0.48, VEGETATION: 0.30, TRUNK: 0.22, TERRAIN: 0.26, POST: 0.55, SIGN: 0.90}
URBAN_STUFF = (ROAD, PARKING, SIDEWALK, VEGETATION, TERRAIN, BUILDING)  # instance id 0
SCENES = ("offroad", "urban")
GENERATOR = "annotator demo-data"
SEQUENCE = Path("sequences") / "00"
_FRAME_FILE = re.compile(r"(\d{6})\.(bin|label|npy)")


@dataclass(frozen=True)
class DemoConfig:
    """Everything that defines a demo sequence; equal configs give byte-identical output."""

    frames: int = 10
    seed: int = 0
    sensor: str = "os1-64"
    frame_spacing_m: float = 1.0
    sensor_height_m: Optional[float] = None  # None: the scene's (off-road 1.0 m, urban 1.73 m as KITTI's)
    intensity_constant: float = 1.0e6  # C of the LiDAR equation, raw counts * m^2
    noise_rel: float = 0.02  # sigma of the multiplicative Gaussian intensity noise
    eta_k: float = 0.045  # true near-range model, deliberately not the profile default
    eta_d: float = -1.0
    eta_r_n: float = 12.0
    min_range_m: float = 0.3
    max_range_m: float = 120.0
    instance_rho_jitter: float = 0.03  # per-object reflectivity varies by up to +-3 %
    ground_cell_m: float = 0.5  # the off-road ground grid (the street's is 0.25 m)
    ground_margin_m: float = 80.0
    reflectivity: dict[int, float] = field(default_factory=lambda: {**DEFAULT_REFLECTIVITY, **URBAN_REFLECTIVITY})
    scene: str = "offroad"  # or "urban": a street (road, parking, curb, sidewalk, terrain, buildings)
    curb_m: float = 0.14  # the urban sidewalk's height above the road
    # The vendor-style 8-bit response of Velodyne profiles (``sensor="vlp-32c"``), see the module docstring.
    vendor_gain: float = 1.2  # g
    vendor_compression: float = 0.7  # s: the vendor's nonlinear 8-bit mapping
    vendor_incidence_exponent: float = 0.5  # gamma_v: surfaces look less angle-dependent than Lambertian
    vendor_range_exponent: float = 0.5  # p: falloff the vendor calibration leaves beyond R_ref
    vendor_range_ref_m: float = 10.0  # R_ref
    vendor_eta_k: float = 0.12  # eta_v: a shorter, steeper near-range curve than the Ouster-like one
    vendor_eta_d: float = -0.5
    vendor_eta_r_n: float = 8.0
    vendor_noise_rel: float = 0.03

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise AnnotatorError(f"--frames must be at least 1, not {self.frames}")
        if self.seed < 0:
            raise AnnotatorError(f"--seed must be a non-negative integer, not {self.seed}")
        if self.scene not in SCENES:
            raise AnnotatorError(f"--scene {self.scene}: use one of {', '.join(SCENES)}")

    @property
    def mount_height_m(self) -> float:
        """The sensor's height above the ground (road) under it."""
        if self.sensor_height_m is not None:
            return self.sensor_height_m
        return 1.73 if self.scene == "urban" else 1.0

    @property
    def class_names(self) -> dict[int, str]:
        """The scene's classes: RELLIS-3D raw ids off-road, SemanticKITTI raw ids in the street."""
        return URBAN_CLASS_NAMES if self.scene == "urban" else CLASS_NAMES

    @property
    def near_range(self) -> NearRangeModel:
        return NearRangeModel(k=self.eta_k, d=self.eta_d, r_n=self.eta_r_n)

    @property
    def vendor_near_range(self) -> NearRangeModel:
        return NearRangeModel(k=self.vendor_eta_k, d=self.vendor_eta_d, r_n=self.vendor_eta_r_n)


# ---------------------------------------------------------------- mesh primitives (local frame)

def _grid_tris(nu: int, nv: int, wrap: bool) -> np.ndarray:
    """Triangles (T,3) of a nu x nv vertex grid (index i*nv + j); ``wrap`` closes the j direction."""
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv if wrap else nv - 1), indexing="ij")
    j1 = (j + 1) % nv
    a, b, c, d = i * nv + j, (i + 1) * nv + j, (i + 1) * nv + j1, i * nv + j1
    return np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)


def _revolve(r, z, seg: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about +z of the profile (r_i, z_i) in metres: vertices (P*seg,3), tris."""
    r, z = np.asarray(r, float), np.asarray(z, float)
    a = np.arange(seg) * (2 * np.pi / seg)
    v = np.stack([r[:, None] * np.cos(a), r[:, None] * np.sin(a), np.repeat(z[:, None], seg, 1)], -1)
    return v.reshape(-1, 3), _grid_tris(len(r), seg, wrap=True)


def _cylinder(radius: float, z0: float, z1: float, seg: int = 16):
    """Closed cylinder along z from z0 to z1."""
    return _revolve([0, radius, radius, 0], [z0, z0, z1, z1], seg)


def _ellipsoid(rx: float, ry: float, rz: float, seg: int = 20, rings: int = 12):
    """Closed ellipsoid centred at the origin."""
    t = np.linspace(0, np.pi, rings + 1)
    v, f = _revolve(np.sin(t), -np.cos(t), seg)
    return v * [rx, ry, rz], f


_BOX_QUADS = np.array([[0, 2, 6, 4], [1, 3, 7, 5], [0, 1, 5, 4], [2, 3, 7, 6], [0, 1, 3, 2], [4, 5, 7, 6]])


def _box(sx: float, sy: float, sz: float, z0: float = 0.0):
    """Axis-aligned box centred on x, y, from z0 to z0 + sz (8 vertices, 12 triangles)."""
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1
    v = (bits - [0.5, 0.5, 0.0]) * [sx, sy, sz] + [0, 0, z0]
    return v, np.concatenate([_BOX_QUADS[:, [0, 1, 2]], _BOX_QUADS[:, [0, 2, 3]]])


def _rot(yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """Rotation matrix Rz(yaw) @ Ry(pitch) @ Rx(roll), radians."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def _moved(part, rot=None, offset=(0.0, 0.0, 0.0)):
    v, f = part
    return (v if rot is None else v @ rot.T) + offset, f


def _jitter(part, rng: np.random.Generator, amp: float, freq: float = 2.5):
    """Scale a centred part radially by a smooth random factor 1 +- amp (natural-looking shapes)."""
    v, f = part
    d = v / (np.linalg.norm(v, axis=1, keepdims=True) + 1e-9)
    k, ph = rng.normal(0, freq, (3, 3)), rng.uniform(0, 2 * np.pi, 3)
    return v * (1 + amp / np.sqrt(3) * np.sin(d @ k.T + ph).sum(1))[:, None], f


# ---------------------------------------------------------------- objects (base at z = 0, facing +x)

def _tree(rng):
    h, r = rng.uniform(2.0, 4.0), rng.uniform(0.12, 0.3)
    parts = [_cylinder(r, -0.3, h + 0.5, 14)]
    if rng.random() < 0.5:  # broadleaf: a lumpy ellipsoid crown
        rxy, rz = rng.uniform(1.5, 3.0), rng.uniform(1.5, 2.8)
        parts.append(_moved(_jitter(_ellipsoid(rxy, rxy, rz, 24, 14), rng, 0.12), offset=(0, 0, h + 0.7 * rz)))
    else:  # conifer: a cone
        rb, hc = rng.uniform(1.2, 2.2), rng.uniform(4.0, 7.0)
        parts.append(_revolve([0, rb, 0], [h * 0.5, h * 0.5, h * 0.5 + hc], 20))
    return parts


def _bush(rng):
    rxy, rz = rng.uniform(0.5, 1.2), rng.uniform(0.4, 0.9)
    return [_moved(_jitter(_ellipsoid(rxy, rxy * rng.uniform(0.7, 1.0), rz, 18, 10), rng, 0.15, 4.0),
                   offset=(0, 0, 0.6 * rz))]


def _person(rng):
    s = rng.uniform(1.6, 1.9) / 1.75
    parts = [_moved(_cylinder(0.08, -0.05, 0.88, 12), offset=(0, y, 0)) for y in (-0.1, 0.1)]
    parts += [_moved(_cylinder(0.05, 0.82, 1.45, 10), offset=(0, y, 0)) for y in (-0.25, 0.25)]
    torso, f = _cylinder(0.18, 0.85, 1.52, 16)
    parts += [(torso * [0.7, 1, 1], f), _moved(_ellipsoid(0.11, 0.1, 0.12, 14, 8), offset=(0, 0, 1.63))]
    return [(v * s, f) for v, f in parts]


def _vehicle(rng):
    wheels = [_moved(_cylinder(0.36, -0.13, 0.13, 18), _rot(roll=np.pi / 2), (x, y, 0.36))
              for x in (-1.45, 1.45) for y in (-0.8, 0.8)]
    return [_box(4.5, 1.8, 0.65, 0.35), _moved(_box(2.4, 1.6, 0.5, 1.0), offset=(-0.3, 0, 0))] + wheels


def _pole(rng):
    return [_cylinder(rng.uniform(0.08, 0.12), -0.2, rng.uniform(4.0, 7.0), 12)]


def _barrier(rng):
    return [_box(2.0, 0.6, 0.35, -0.05), _box(2.0, 0.25, 0.5, 0.3)]


def _log(rng):
    r, length = rng.uniform(0.15, 0.3), rng.uniform(2.0, 5.0)
    return [_moved(_cylinder(r, -length / 2, length / 2, 16), _rot(pitch=np.pi / 2), (0, 0, 0.85 * r))]


def _rock(rng):
    r = rng.uniform(0.08, 0.3)
    v, f = _ellipsoid(r, r * rng.uniform(0.6, 1), r * rng.uniform(0.5, 0.8), 8, 5)
    return [_moved((v * rng.uniform(0.8, 1.2, (len(v), 1)), f), offset=(0, 0, 0.2 * r))]


# ---------------------------------------------------------------- terrain, path and scene assembly

class _Terrain:
    """Gently undulating ground height h(x, y) in metres (a few seeded sinusoids, slopes < ~0.2)."""

    def __init__(self, rng):
        self.ph = rng.uniform(0, 2 * np.pi, 4)

    def __call__(self, x, y):
        p, tau = self.ph, 2 * np.pi
        return (0.35 * np.sin(tau * x / 37 + p[0]) * np.cos(tau * y / 29 + p[1])
                + 0.2 * np.sin(tau * (x + y) / 17 + p[2]) + 0.04 * np.sin(tau * (x - 2 * y) / 7 + p[3]))


class _Path:
    """A smooth S-shaped path y = A sin(2 pi x / L + phi), parametrised by arc length s (metres)."""

    def __init__(self, rng, s_lo: float, s_hi: float, bend: float = 1.0):
        amp, wavelength, phase = bend * rng.uniform(2, 4), rng.uniform(50, 70), rng.uniform(0, 2 * np.pi)
        u = np.arange(s_lo - 1, s_hi + 1, 0.05)
        y = amp * np.sin(2 * np.pi * u / wavelength + phase)
        self.heading = np.arctan(amp * 2 * np.pi / wavelength * np.cos(2 * np.pi * u / wavelength + phase))
        s = np.concatenate([[0], np.cumsum(np.hypot(np.diff(u), np.diff(y)))])
        self.s, self.x, self.y = s - np.interp(0, u, s), u, y

    def at(self, s, lateral=0.0):
        """World (x, y, heading) of the point ``lateral`` metres left of the path at arc length s."""
        h = np.interp(s, self.s, self.heading)
        return (np.interp(s, self.s, self.x) - lateral * np.sin(h),
                np.interp(s, self.s, self.y) + lateral * np.cos(h), h)


class _Street:
    """An urban street along the path, by lateral offset u (metres, left positive) from its centre
    line: road to 3.5 m, then a parking lane on some stretches (road elsewhere) to 6 m, a curb of
    ``curb_m``, sidewalk to 9 m, a terrain strip to 12 m, terrain beyond (buildings stand there).
    ``street(x, y)`` is the surface height: a quarter of the off-road relief, a 2 % camber, the curb."""

    ROAD_M, LANE_M, WALK_M, STRIP_M = 3.5, 6.0, 9.0, 12.0

    def __init__(self, rng, terrain: _Terrain, path: _Path, s_lo: float, s_hi: float, curb_m: float):
        self.terrain, self.path, self.curb_m = terrain, path, curb_m
        starts = np.arange(s_lo, s_hi, 30.0)
        self.parking = [[(a, a + rng.uniform(12, 24)) for a in starts + rng.uniform(0, 6, len(starts))
                         if rng.random() < 0.7] for _ in range(2)]  # right side (u < 0), left side

    def station(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """(s, u) of world points: arc length and lateral offset (the path is a function y = f(x))."""
        p = self.path
        return np.interp(x, p.x, p.s), (y - np.interp(x, p.x, p.y)) * np.cos(np.interp(x, p.x, p.heading))

    def parked(self, s, u) -> np.ndarray:
        """Whether (s, u) is on a stretch with a parking lane on that side."""
        out = np.zeros(np.shape(s), bool)
        for side, spans in zip((-1, 1), self.parking):
            for a, b in spans:
                out |= (np.sign(u) == side) & (s >= a) & (s < b)
        return out

    def __call__(self, x, y):
        return self.height(x, y, self.station(x, y)[1])

    def height(self, x, y, u):
        """The surface height at world (x, y), lateral offset u."""
        a = np.abs(u)
        return 0.25 * self.terrain(x, y) - 0.02 * np.minimum(a, self.LANE_M) + self.curb_m * (a >= self.LANE_M)

    def classes(self, s, u) -> np.ndarray:
        """The ground class (SemanticKITTI raw id) at arc length s, lateral offset u; the curb's face
        (the last 2 mm before ``LANE_M``) is sidewalk, as SemanticKITTI labels it."""
        a = np.abs(u)
        lane = np.where(self.parked(s, u), PARKING, ROAD)
        return np.select([a < self.ROAD_M, a < self.LANE_M - 2e-3, a < self.WALK_M], [ROAD, lane, SIDEWALK], TERRAIN)


class _SceneBuilder:
    """Collects triangles with per-triangle semantic id, instance id and reflectivity."""

    def __init__(self, cfg: DemoConfig, rng, terrain: _Terrain, path: _Path):
        self.cfg, self.rng, self.terrain, self.path = cfg, rng, terrain, path
        self.v, self.f, self.sem, self.inst, self.rho, self.n = [], [], [], [], [], 0
        self.occupied = np.zeros((0, 3))  # (x, y, radius) footprints
        self.instances: list[dict] = []

    def add(self, parts, sem, inst, rho, rot=None, offset=(0.0, 0.0, 0.0)):
        for v, f in parts:
            v = (v if rot is None else v @ rot.T) + offset
            self.v.append(v)
            self.f.append(f + self.n)
            self.sem.append(np.broadcast_to(sem, len(f)))
            self.inst.append(np.full(len(f), inst))
            self.rho.append(np.broadcast_to(np.float32(rho), len(f)))
            self.n += len(v)

    def new_instance(self, cls: int, x: float, y: float, radius: float) -> tuple[int, np.float32]:
        """Reserve a footprint, an instance id and a (slightly varied) reflectivity."""
        inst = len(self.instances) + 1
        if inst > 0xFFFF:
            raise AnnotatorError("too many objects for 16-bit instance ids: use fewer --frames")
        self.occupied = np.vstack([self.occupied, [x, y, radius]])
        jitter = self.cfg.instance_rho_jitter * self.rng.uniform(-1, 1)
        rho = np.float32(self.cfg.reflectivity[cls] * (1 + jitter))
        xy = [round(float(x), 3), round(float(y), 3)]
        self.instances.append({"id": inst, "class": cls, "rho": float(rho), "xy": xy})
        return inst, rho

    def place(self, make, cls, x, y, yaw, radius) -> bool:
        """Add one object instance at ground level if its footprint is free."""
        if not self.free(x, y, radius):
            return False
        inst, rho = self.new_instance(cls, x, y, radius)
        self.add(make(self.rng), cls, inst, rho, _rot(yaw), (x, y, float(self.terrain(x, y))))
        return True

    def scatter(self, make, cls, step, lat, radius, sides=(-1, 1), s_range=None):
        """One object about every ``step`` m of path, |lateral| in ``lat``, on a random side."""
        lo, hi = s_range or (self.s_lo, self.s_hi)
        for s in np.arange(lo, hi, step) + self.rng.uniform(0, step, int(np.ceil((hi - lo) / step))):
            side = self.rng.choice(sides)
            x, y, h = self.path.at(s, side * self.rng.uniform(*lat))
            self.place(make, cls, x, y, h + self.rng.normal(0, 0.3), radius)

    def fence(self, s0: float, lateral: float, length: float = 16.0, post_gap: float = 2.5, cls: int = FENCE):
        """One fence instance of posts and two rails, parallel to the path, following the ground."""
        x, y, h = self.path.at(s0 + np.arange(0, length + 0.1, post_gap), lateral)
        p = np.stack([x, y, self.terrain(x, y)], -1)
        inst, rho = self.new_instance(cls, *self.path.at(s0 + length / 2, lateral)[:2], length / 2 + 1)
        for i in range(len(p)):
            self.add([_box(0.1, 0.1, 1.4, -0.2)], cls, inst, rho, _rot(h[i]), p[i])
        for a, b in zip(p[:-1], p[1:]):
            d = b - a
            rot = _rot(np.arctan2(d[1], d[0]), -np.arctan2(d[2], np.hypot(d[0], d[1])))
            rails = [_box(np.linalg.norm(d), 0.04, 0.1, z) for z in (0.45, 1.05)]
            self.add(rails, cls, inst, rho, rot, (a + b) / 2)

    def ground(self, x0, x1, y0, y1, blobs):
        """The ground grid, material per triangle from noisy-edged patches (class, cx, cy, r, phase)."""
        c = self.cfg.ground_cell_m
        gx, gy = np.meshgrid(np.arange(x0, x1 + c, c), np.arange(y0, y1 + c, c), indexing="ij")
        v = np.stack([gx, gy, self.terrain(gx, gy)], -1).reshape(-1, 3)
        f = _grid_tris(gx.shape[0], gx.shape[1], wrap=False)
        centre = v[f].mean(axis=1)
        sem = np.full(len(f), GRASS)
        for cls, cx, cy, r, ph in blobs:  # later patches override earlier ones (puddles in mud)
            dx, dy = centre[:, 0] - cx, centre[:, 1] - cy
            theta = np.arctan2(dy, dx)
            edge = r * (1 + 0.2 * np.sin(3 * theta + ph) + 0.1 * np.sin(5 * theta + 2 * ph))
            sem[np.hypot(dx, dy) < edge] = cls
        rho = np.array([self.cfg.reflectivity[s] for s in GROUND_CLASSES], np.float32)
        self.add([(v, f)], sem, 0, rho[np.searchsorted(GROUND_CLASSES, sem)])

    def street_ground(self, street: _Street, s0: float, s1: float, u_max: float, cell: float = 0.25):
        """The street's ground: a grid along the path (arc length x lateral offset) whose columns
        meet the curb, so its face is vertical; class per triangle from ``street.classes``; terrain
        gets 2 cm of roughness."""
        curb = street.LANE_M * np.array([-1, 1])
        u = np.unique(np.round(np.concatenate([np.arange(-u_max, u_max + cell, cell), curb, curb * (1 - 1e-4)]), 6))
        gs, gu = np.meshgrid(np.arange(s0, s1 + cell, cell), u, indexing="ij")
        gx, gy, _ = self.path.at(gs, gu)
        gz = street.height(gx, gy, gu)
        gz += np.where(np.abs(gu) >= street.WALK_M, 0.02, 0.0) * self.rng.standard_normal(gz.shape)
        v = np.stack([gx, gy, gz], -1).reshape(-1, 3)
        f = _grid_tris(gs.shape[0], gs.shape[1], wrap=False)
        sem = street.classes(gs.reshape(-1)[f].mean(axis=1), gu.reshape(-1)[f].mean(axis=1))
        rho = np.zeros(256, np.float32)
        for c in (ROAD, PARKING, SIDEWALK, TERRAIN):
            rho[c] = self.cfg.reflectivity[c]
        self.add([(v, f)], sem, 0, rho[sem])

    def stuff(self, parts, cls, x, y, yaw, radius, z=None):
        """Add a class without instances (instance 0) at (x, y), on the ground unless ``z``; reserves its footprint."""
        self.occupied = np.vstack([self.occupied, [x, y, radius]])
        z = float(self.terrain(x, y)) if z is None else z
        self.add(parts, cls, 0, np.float32(self.cfg.reflectivity[cls]), _rot(yaw), (x, y, z))

    def free(self, x, y, radius) -> bool:
        return not np.any(np.hypot(self.occupied[:, 0] - x, self.occupied[:, 1] - y) < self.occupied[:, 2] + radius)

    def arrays(self):
        """Vertices (V,3) float32, triangles (T,3) uint32, sem (T,), inst (T,), rho (T,) float32."""
        v, f = np.concatenate(self.v).astype(np.float32), np.concatenate(self.f)
        keep = np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1) > 1e-8
        return (v, f[keep].astype(np.uint32), np.concatenate(self.sem)[keep].astype(np.uint16),
                np.concatenate(self.inst)[keep].astype(np.uint16), np.concatenate(self.rho)[keep])


def _populate_urban(b: _SceneBuilder, length: float) -> None:
    """The street's ground, buildings, parked and oncoming cars, trees, hedges, poles with signs,
    fences and people on the sidewalks (SemanticKITTI classes)."""
    street, rng, (lo, hi) = b.terrain, b.rng, (b.s_lo, b.s_hi)
    for side in (-1, 1):
        _buildings(b, side, lo - 35.0, hi + 35.0)
    for side, spans in zip((-1, 1), street.parking):
        for a, c in spans:
            for s in np.arange(a + 3.0, c - 2.0, 5.6):
                if rng.random() < 0.75:
                    x, y, h = b.path.at(s, side * 4.8)
                    b.place(_vehicle, CAR, x, y, h + rng.normal(0, 0.04), 2.2)
    stations = np.arange(lo, hi, 25.0)
    for s in stations + rng.uniform(0, 25, len(stations)):
        if rng.random() < 0.5:  # oncoming traffic in the left lane, stopped
            x, y, h = b.path.at(s, _Street.ROAD_M / 2)
            b.place(_vehicle, CAR, x, y, h + np.pi, 2.2)
    for side in (-1, 1):
        _street_furniture(b, side, lo, hi)
    b.scatter(_person, WALKER, 7.0, (_Street.LANE_M + 0.8, _Street.WALK_M - 0.5), 0.6)
    m = b.cfg.ground_margin_m
    b.street_ground(street, -m, length + m, m)


def _buildings(b: _SceneBuilder, side: int, s0: float, s1: float) -> None:
    """A row of box buildings behind the terrain strip, some gaps between them."""
    rng, s = b.rng, s0
    while s < s1:
        width, depth, height = rng.uniform(8, 22), rng.uniform(8, 14), rng.uniform(4, 16)
        front = _Street.STRIP_M + rng.uniform(0.3, 3.0)
        x, y, h = b.path.at(s + width / 2, side * (front + depth / 2))
        b.stuff([_box(width, depth, height + 0.5, -0.5)], BUILDING, x, y, h, min(width, depth) / 2)
        s += width + (rng.uniform(0, 2) if rng.random() < 0.6 else rng.uniform(5, 12))


def _street_furniture(b: _SceneBuilder, side: int, lo: float, hi: float) -> None:
    """Trees (trunk and crown) and hedges on the terrain strip, poles (some with a sign) at the
    curb, a fence now and then along the strip's back."""
    rng, inner = b.rng, _Street.LANE_M + 0.4
    stations = np.arange(lo, hi, 9.0)
    for s in stations + rng.uniform(-2, 2, len(stations)):
        x, y, h = b.path.at(s, side * rng.uniform(9.8, 11.2))
        if not b.free(x, y, 1.0):
            continue
        trunk_h, r = rng.uniform(2.0, 3.5), rng.uniform(0.12, 0.25)
        inst, rho = b.new_instance(TRUNK, x, y, 1.0)
        z = float(b.terrain(x, y))
        b.add([_cylinder(r, -0.2, trunk_h + 0.4, 12)], TRUNK, inst, rho, None, (x, y, z))
        rxy, rz = rng.uniform(1.5, 2.8), rng.uniform(1.3, 2.4)
        crown = _jitter(_ellipsoid(rxy, rxy, rz, 22, 12), rng, 0.12)
        b.add([crown], VEGETATION, 0, np.float32(b.cfg.reflectivity[VEGETATION]), None, (x, y, z + trunk_h + 0.8 * rz))
    for s in np.arange(lo, hi, 3.0):
        x, y, h = b.path.at(s + rng.uniform(0, 3), side * rng.uniform(9.6, 11.4))
        if rng.random() < 0.35 and b.free(x, y, 0.8):
            b.stuff(_bush(rng), VEGETATION, x, y, h, 0.8)
    stations = np.arange(lo, hi, 16.0)
    for s in stations + rng.uniform(0, 16, len(stations)):
        x, y, h = b.path.at(s, side * inner)
        if b.place(_pole, POST, x, y, h, 0.4) and rng.random() < 0.5:
            inst, rho = b.new_instance(SIGN, x, y, 0.0)
            board = _box(0.04, 0.7, 0.7, rng.uniform(2.2, 2.8))
            b.add([board], SIGN, inst, rho, _rot(h), (x, y, float(b.terrain(x, y))))
    for s in np.arange(lo, hi, 45.0):
        b.fence(s + rng.uniform(0, 20), side * (_Street.STRIP_M - 0.3), length=12.0, cls=RAILING)


@dataclass
class DemoFrame:
    """One simulated scan, organised column-major (index = column * rows + ring), N = rows*columns.

    points (N,4) float32 x,y,z (sensor frame, m) and intensity raw/65535; labels (N,) uint32
    packed; reflectivity (N,) float32; normals (N,3) float32 unit, towards the sensor; range (N,)
    float32 m; raw (N,) float64 counts. No-returns are zero everywhere.
    """

    points: np.ndarray
    labels: np.ndarray
    reflectivity: np.ndarray
    normals: np.ndarray
    range: np.ndarray
    raw: np.ndarray


class DemoScene:
    """The ray-castable scene, the sensor and the ego poses (sensor-to-world 4x4, one per frame)."""

    def __init__(self, cfg: DemoConfig):
        import open3d as o3d

        self.cfg, self.profile = cfg, load_profile(cfg.sensor)
        # Velodyne profiles get the vendor-style 8-bit intensity; the rest the Ouster-like 16-bit one.
        self.vendor8 = self.profile.vendor == "velodyne"
        rng = np.random.default_rng([cfg.seed, 1])
        length = (cfg.frames - 1) * cfg.frame_spacing_m
        bend = 0.25 if cfg.scene == "urban" else 1.0  # a street bends less than a trail
        terrain, path = _Terrain(rng), _Path(rng, -cfg.ground_margin_m, length + cfg.ground_margin_m, bend)
        lateral = 0.0
        if cfg.scene == "urban":  # the street's surface is the ground; the sensor drives in the right lane
            terrain, lateral = _Street(rng, terrain, path, -40.0, length + 40.0, cfg.curb_m), -_Street.ROAD_M / 2
        b = _SceneBuilder(cfg, rng, terrain, path)
        b.s_lo, b.s_hi = -35.0, length + 35.0  # objects this far beyond the first and last frame
        (_populate_urban if cfg.scene == "urban" else self._populate)(b, length)
        self.vertices, self.triangles, self.tri_sem, self.tri_inst, self.tri_rho = b.arrays()
        self.instances = b.instances
        v, f = self.vertices.astype(np.float64), self.triangles
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        self.tri_normals = n / np.linalg.norm(n, axis=1, keepdims=True)  # (T,3) unit, world frame
        self.raycaster = o3d.t.geometry.RaycastingScene()
        self.raycaster.add_triangles(o3d.core.Tensor(self.vertices), o3d.core.Tensor(self.triangles))
        x, y, h = path.at(np.arange(cfg.frames) * cfg.frame_spacing_m, lateral)
        self.poses = np.tile(np.eye(4), (cfg.frames, 1, 1))
        self.poses[:, :3, :3] = [_rot(a) for a in h]
        self.poses[:, :3, 3] = np.stack([x, y, terrain(x, y) + cfg.mount_height_m], -1)
        self.directions = ray_directions(self.profile)

    @staticmethod
    def _populate(b: _SceneBuilder, length: float) -> None:
        """Ground patches and objects: near band (< 8 m) for people, vehicle and small things."""
        rng, (lo, hi) = b.rng, (b.s_lo, b.s_hi)
        n_veh = max(1, round(length / 30))
        for j in range(n_veh):  # parked on the left, centred on its stretch of path
            x, y, h = b.path.at((j + 0.5) * length / n_veh, 7.0)
            b.place(_vehicle, VEHICLE, x, y, h + rng.normal(0, 0.2), 3.2)
        b.scatter(_person, PERSON, 6.0, (4.0, 6.0), 0.6, sides=(-1,), s_range=(lo + 3, hi))
        b.scatter(_person, PERSON, 12.0, (4.5, 7.0), 0.6, sides=(1,))
        b.scatter(_barrier, BARRIER, 9.0, (3.5, 6.0), 1.2)
        b.scatter(_pole, POLE, 12.0, (3.5, 8.0), 0.4)
        b.scatter(_log, LOG, 8.0, (3.5, 12.0), 2.0)
        for s in np.arange(lo, hi, 10.0):
            x, y, _ = b.path.at(s + rng.uniform(0, 10), rng.choice([-1, 1]) * rng.uniform(3.0, 9.0))
            for dx, dy in rng.uniform(-1.5, 1.5, (rng.integers(6, 13), 2)):
                b.place(_rock, RUBBLE, x + dx, y + dy, rng.uniform(0, 2 * np.pi), 0.1)
        for s in np.arange(lo, hi, 40.0):
            b.fence(s + rng.uniform(0, 20), rng.choice([-1, 1]) * rng.uniform(10.0, 13.0))
        b.scatter(_bush, BUSH, 2.5, (7.0, 22.0), 1.2)
        b.scatter(_tree, TREE, 1.5, (9.0, 35.0), 2.5)
        blobs = []
        for k, s in enumerate(np.arange(lo + 30, hi - 20, 10.0)):  # alternating patches near the path
            x, y, _ = b.path.at(s + rng.uniform(-2, 2), rng.uniform(-8, 8))
            if k % 2:
                blobs.append((CONCRETE, x, y, rng.uniform(3, 5), rng.uniform(0, 6.3)))
            else:
                blobs += [(MUD, x, y, rng.uniform(3.5, 5.5), rng.uniform(0, 6.3)),
                          (PUDDLE, x + 0.5, y, rng.uniform(1.2, 2.2), rng.uniform(0, 6.3))]
        m, x_end, y = b.cfg.ground_margin_m, b.path.at(np.array([0.0, length]))[0], b.path.y
        b.ground(x_end[0] - m, x_end[1] + m, y.min() - m, y.max() + m, blobs)

    def frame(self, index: int, directions: Optional[np.ndarray] = None) -> DemoFrame:
        """Ray cast frame ``index`` and apply the intensity model (noise seeded by seed and index).

        ``directions``: (R, 3) unit rays in the sensor frame to cast instead of the profile's beams
        (a sensor without beams); the frame then holds R points in their order, not a grid.
        """
        import open3d as o3d

        cfg, rot, origin = self.cfg, self.poses[index, :3, :3], self.poses[index, :3, 3]
        d = self.directions if directions is None else np.asarray(directions, np.float64)
        rays = np.concatenate([np.broadcast_to(origin, d.shape), d @ rot.T], 1).astype(np.float32)
        hit = self.raycaster.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy().astype(np.float64)
        valid = np.isfinite(t) & (t >= cfg.min_range_m) & (t <= cfg.max_range_m)
        prim = np.where(valid, hit["primitive_ids"].numpy(), 0).astype(np.int64)
        t = np.where(valid, t, 0.0)
        normals = self.tri_normals[prim] @ rot  # world -> sensor frame
        dot = np.sum(normals * d, axis=1)
        normals *= np.where(dot > 0, -1.0, 1.0)[:, None]  # face the sensor
        cos = np.abs(dot)
        rho = np.where(valid, self.tri_rho[prim], 0).astype(np.float32)
        noise = np.random.default_rng([cfg.seed, 2, index]).standard_normal(len(t))
        if self.vendor8:
            raw = self._vendor_intensity(t, rho, cos, noise, valid)
            stored = raw  # 0-255 as the vendor reports it (RELLIS-3D's VLP-32C files)
        else:
            eta = cfg.near_range.eta(t, floor=0.0).astype(np.float64)
            with np.errstate(divide="ignore", invalid="ignore"):
                raw = cfg.intensity_constant * eta * rho * cos / t**2 * (1 + cfg.noise_rel * noise)
            raw = np.where(valid, np.clip(np.rint(raw), 0, 65535), 0.0)
            stored = raw / 65535.0
        xyz = d * t[:, None]
        points = np.concatenate([xyz, stored[:, None]], 1).astype(np.float32)
        labels = pack_labels(np.where(valid, self.tri_sem[prim], 0), np.where(valid, self.tri_inst[prim], 0))
        return DemoFrame(points, labels, rho, np.where(valid[:, None], normals, 0).astype(np.float32),
                         t.astype(np.float32), raw)

    def _vendor_intensity(self, t: np.ndarray, rho: np.ndarray, cos: np.ndarray, noise: np.ndarray,
                          valid: np.ndarray) -> np.ndarray:
        """The vendor-style 8-bit intensity (module docstring) of ranges ``t``, float64 0..255, 0 where invalid."""
        cfg = self.cfg
        eta = cfg.vendor_near_range.eta(t, floor=0.0).astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            falloff = np.minimum(1.0, cfg.vendor_range_ref_m / np.maximum(t, 1e-6)) ** cfg.vendor_range_exponent
            x = cfg.vendor_gain * rho * np.abs(cos) ** cfg.vendor_incidence_exponent * eta * falloff
            i = 255.0 * np.maximum(x, 0.0) ** cfg.vendor_compression * (1 + cfg.vendor_noise_rel * noise)
        return np.where(valid, np.clip(np.rint(i), 0, 255), 0.0)

    def truth(self) -> dict:
        """The demo_truth.json content: everything needed to check calibration against truth."""
        cfg = self.cfg
        if self.vendor8:
            return {**self._truth(), "near_range": {"k": cfg.vendor_eta_k, "d": cfg.vendor_eta_d, "r_n": cfg.vendor_eta_r_n},
                    "intensity_scale": 1.0, "noise_rel": cfg.vendor_noise_rel,
                    "vendor": {"gain": cfg.vendor_gain, "compression": cfg.vendor_compression,
                               "incidence_exponent": cfg.vendor_incidence_exponent,
                               "range_exponent": cfg.vendor_range_exponent, "range_ref_m": cfg.vendor_range_ref_m},
                    "model": "stored intensity = round(255 * (gain * rho * |n.r|^incidence_exponent * eta(R) * "
                             "min(1, range_ref_m / R)^range_exponent)^compression * (1 + noise_rel * N(0,1))) "
                             "clipped to [0, 255]; eta(R) = 1 - exp(-k max(R + d, 0)^2) for R < r_n else 1"}
        return self._truth()

    def _truth(self) -> dict:
        cfg = self.cfg
        return {
            "generator": GENERATOR, "version": 1, "seed": cfg.seed, "frames": cfg.frames,
            "sensor": cfg.sensor, "scene": cfg.scene, "sensor_height_m": cfg.mount_height_m,
            "frame_spacing_m": cfg.frame_spacing_m,
            "near_range": {"k": cfg.eta_k, "d": cfg.eta_d, "r_n": cfg.eta_r_n},
            "intensity_constant": cfg.intensity_constant, "noise_rel": cfg.noise_rel,
            "intensity_scale": 65535.0, "min_range_m": cfg.min_range_m, "max_range_m": cfg.max_range_m,
            "model": "raw = round(C * eta(R) * rho * |n.r| / R^2 * (1 + noise_rel * N(0,1))) clipped to "
                     "[0, 65535]; eta(R) = 1 - exp(-k max(R + d, 0)^2) for R < r_n else 1; "
                     "stored intensity = raw / 65535",
            "instance_rho_jitter": cfg.instance_rho_jitter,
            "reflectivity": {str(c): {"name": name, "rho": cfg.reflectivity[c]}
                             for c, name in sorted(cfg.class_names.items())},
            "instances": [{**i, "name": cfg.class_names[i["class"]]} for i in self.instances],
        }


def ray_directions(profile: SensorProfile) -> np.ndarray:
    """Unit ray directions (columns*rows, 3) in the sensor frame, index = column * rows + ring.

    Ring r has elevation ``beam_altitudes_deg[r]``; column c has azimuth -2 pi c / columns
    (column 0 along +x, clockwise seen from above, like Ouster).
    """
    el = np.radians(np.asarray(profile.beam_altitudes_deg, dtype=np.float64))
    az = -2 * np.pi * np.arange(profile.columns) / profile.columns
    a, e = np.meshgrid(az, el, indexing="ij")
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)


@dataclass(frozen=True)
class DemoSummary:
    sequence_dir: Path
    frames: int
    points_per_frame: int
    valid_points: int
    seconds: float

    def line(self) -> str:
        return (f"wrote {self.frames} demo frames ({self.points_per_frame} points each, "
                f"{self.valid_points / self.frames:.0f} returns per frame) to {self.sequence_dir} "
                f"in {self.seconds:.1f} s")


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _prepare_out(out: Path, frames: int) -> Path:
    """Check OUT is new, empty or a previous demo output; drop stale frames beyond ``frames``."""
    seq = out / SEQUENCE
    if out.exists() and not out.is_dir():
        raise AnnotatorError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()):
        try:
            ours = json.loads((seq / "demo_truth.json").read_text()).get("generator") == GENERATOR
        except (OSError, ValueError, AttributeError):
            ours = False
        if not ours:
            raise AnnotatorError(f"{out}: folder is not empty and is not a previous demo output; "
                                 "choose a new or empty folder")
    for sub in ("velodyne", "labels", "reflectivity", "normals"):
        for p in (seq / sub).glob("*") if (seq / sub).is_dir() else ():
            m = _FRAME_FILE.fullmatch(p.name)
            if m and int(m.group(1)) >= frames:
                p.unlink()
    return seq


def generate_demo(out: str | Path, cfg: DemoConfig = DemoConfig()) -> DemoSummary:
    """Write the demo sequence to ``out/sequences/00`` (see module docstring for the layout)."""
    start = time.perf_counter()
    seq = _prepare_out(Path(out), cfg.frames)
    scene = DemoScene(cfg)
    atomic_write_text(seq / "demo_truth.json", json.dumps(scene.truth(), indent=1) + "\n")
    atomic_write_text(seq / "calib.txt", "Tr: " + " ".join(f"{v:.6e}" for v in np.eye(4)[:3].ravel()) + "\n")
    atomic_write_text(seq / "poses.txt", format_poses(scene.poses))
    valid = 0
    for i in range(cfg.frames):
        fr = scene.frame(i)
        atomic_write_bytes(seq / "velodyne" / f"{i:06d}.bin", fr.points.tobytes())
        write_labels(seq / "labels" / f"{i:06d}.label", fr.labels)
        atomic_write_bytes(seq / "reflectivity" / f"{i:06d}.npy", _npy_bytes(fr.reflectivity))
        atomic_write_bytes(seq / "normals" / f"{i:06d}.npy", _npy_bytes(fr.normals))
        valid += int(np.count_nonzero(fr.range))
    return DemoSummary(seq, cfg.frames, len(scene.directions), valid, time.perf_counter() - start)
