"""Procedural indoor scenes: the kit's synthetic source domain and its shifted target streams.

URI: `synthetic:indoor?frames=100&seed=0&shift=fog&strength=0.5&size=240x320&sparse=harris`
(`frames=N` is the stream length, default 200; `frames=A:B[:C]` selects a range of the default 200).

A room (floor, four walls, ceiling) of random size holds furniture-like boxes (axis-aligned or yawed, tables
as a top and four legs, wall panels), cylinders and spheres, each with a procedural texture (checker, stripes,
value noise or wood, random colours), lit by a point light plus ambient (Lambertian, no shadows). Rays are cast
for all pixels at once with numpy against the analytic primitives (slab test for boxes, quadratics for spheres
and cylinders); each primitive only tests the pixels inside its projected bounding rectangle. Ray directions
have camera-z 1, so the ray parameter of a hit is its z-depth (metres, float32) directly.

Stream: frame i belongs to scene i // SCENE_LEN (a new room every 75 frames) and sits at step i % SCENE_LEN of a
smooth camera path through that room (an ellipse with a swaying yaw, pitch and height), t = i / 30 s. Every frame
is a pure function of (seed, i), so random access equals sequential reading.

Shifts change the RGB only, never the geometry (`shift=` with `strength=` in [0, 1], default 0.6):
fog (exp(−β·range) blend towards a grey airlight, β up to 0.45 /m), night (exposure and gamma darkening plus
shot and read noise), color (white-balance cast and hue rotation), blur (Gaussian, σ up to 4 px at 320 wide),
noise (strong Gaussian plus salt and pepper), texture (a fraction `strength` of the surfaces, room shell first, gets a
texture family the source never uses: bricks, dots, marble, diagonal tiles).

Speed, measured on this machine's CPU with `OMP_NUM_THREADS=1 taskset -c 1 python -m proxytta_edge.adapters.synthetic --bench
--frames 150 [--shift S]` (240×320, frames spread over two rooms, render_frame only): 57 frames/s with shift=none
or fog, 44 with texture, 39 with night. Through `open_source("synthetic:indoor?frames=60")` with the default
harris sparse sampling, 30 frames/s on one core.
"""
from __future__ import annotations

import argparse
import colorsys
import functools
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .frame import Frame
from .source import BASE_QUERY_KEYS, RecordedSource, SourceError, SourceURI

SCENE_LEN = 75  # frames per room
FPS = 30.0
DEFAULT_FRAMES = 200
DEFAULT_SIZE = (240, 320)
SHIFTS = ("none", "fog", "night", "color", "blur", "noise", "texture")
SOURCE_FAMILIES = ("checker", "stripes", "noise", "wood")
TARGET_FAMILIES = ("bricks", "dots", "marble", "tiles")
_EPS = 1e-4
_NEAR = 0.05  # metres; the screen-space culling ignores geometry nearer than this


# ----------------------------------------------------------------------------------------------- scene description
@dataclass
class Material:
    family: str
    alt_family: str  # used under shift=texture
    c1: np.ndarray  # linear RGB
    c2: np.ndarray
    scale: float  # metres per texture period
    angle: float
    offset: np.ndarray
    rank: float  # position in a random order of the scene's surfaces, in [0, 1): switched when rank < strength


@dataclass
class Prim:
    kind: str  # "box" | "sphere" | "cyl"
    center: np.ndarray  # box/sphere centre; cylinder base centre
    size: np.ndarray  # box half extents; (r,) for a sphere; (r, height) for a cylinder
    yaw: float
    mat: Material
    radius: float = 0.0  # bounding sphere radius (for the screen-space culling)
    bcenter: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass
class Scene:
    dims: np.ndarray  # room extent (x, y=height, z); the room spans [0, dims]
    walls: list[Material]  # -x, +x, floor(-y), ceiling(+y), -z, +z
    prims: list[Prim]
    light: np.ndarray
    light_rgb: np.ndarray
    ambient: float
    fov_deg: float
    path: dict[str, float]


def _colour(rng: np.random.Generator) -> np.ndarray:
    h, s, v = rng.random(), rng.uniform(0.15, 0.75), rng.uniform(0.3, 0.9)
    return np.array(colorsys.hsv_to_rgb(h, s, v), np.float32) ** 2.2


def _material(rng: np.random.Generator, family: str | None = None) -> Material:
    family = family or SOURCE_FAMILIES[rng.integers(len(SOURCE_FAMILIES))]
    c1 = _colour(rng)
    c2 = np.clip(c1 * rng.uniform(0.35, 0.7) + _colour(rng) * rng.uniform(0.0, 0.4), 0, 1).astype(np.float32)
    if family == "wood":
        c1 = np.array([0.45, 0.25, 0.10], np.float32) * rng.uniform(0.6, 1.3)
        c2 = c1 * rng.uniform(0.4, 0.7)
    return Material(family, TARGET_FAMILIES[rng.integers(len(TARGET_FAMILIES))], c1, c2,
                    float(rng.uniform(0.08, 0.6)), float(rng.uniform(0, math.pi)),
                    rng.uniform(0, 50, 2).astype(np.float32), 0.0)


def _bound(p: Prim) -> Prim:
    if p.kind == "box":
        p.bcenter, p.radius = p.center, float(np.linalg.norm(p.size))
    elif p.kind == "sphere":
        p.bcenter, p.radius = p.center, float(p.size[0])
    else:
        r, hgt = p.size
        p.bcenter = p.center + np.array([0, hgt / 2, 0])
        p.radius = float(math.hypot(r, hgt / 2))
    return p


def _path_xz(path: dict[str, float], s: np.ndarray) -> np.ndarray:
    th = path["th0"] + path["dir"] * path["speed"] * s
    return np.stack([path["cx"] + path["rx"] * np.cos(th), path["cz"] + path["rz"] * np.sin(th)], -1)


@functools.lru_cache(maxsize=8)
def make_scene(seed: int, scene_id: int) -> Scene:
    """Room number `scene_id` of stream `seed` (cached: the frames of one room share it)."""
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(scene_id), 0x51DE])
    dims = np.array([rng.uniform(3.5, 7.0), rng.uniform(2.5, 3.2), rng.uniform(3.5, 7.0)])
    walls = [_material(rng) for _ in range(6)]
    path = {"cx": dims[0] / 2 + rng.uniform(-0.3, 0.3), "cz": dims[2] / 2 + rng.uniform(-0.3, 0.3),
            "rx": rng.uniform(0.12, 0.25) * dims[0], "rz": rng.uniform(0.12, 0.25) * dims[2],
            "th0": rng.uniform(0, 2 * math.pi), "dir": float(rng.choice([-1.0, 1.0])),
            "speed": rng.uniform(0.5, 1.2) * math.pi / SCENE_LEN,  # radians per frame: ~¼–½ of a lap per room
            "h": rng.uniform(1.15, 1.6), "yaw_amp": rng.uniform(0.2, 0.8), "yaw_w": rng.uniform(0.02, 0.06),
            "yaw_ph": rng.uniform(0, 2 * math.pi), "yaw_off": rng.uniform(-0.5, 0.5),
            "pitch0": rng.uniform(-0.3, -0.05), "pitch_amp": rng.uniform(0.02, 0.12), "roll_amp": rng.uniform(0, 0.05)}
    track = _path_xz(path, np.linspace(0, SCENE_LEN, 64))

    def free(x: float, z: float, rad: float, clearance: float = 0.6) -> bool:
        if not (rad < x < dims[0] - rad and rad < z < dims[2] - rad):
            return False
        if np.min(np.hypot(track[:, 0] - x, track[:, 1] - z)) < rad + clearance:
            return False
        return all(math.hypot(x - q.bcenter[0], z - q.bcenter[2]) > rad + 0.6 * q.radius for q in prims)

    prims: list[Prim] = []
    tops: list[tuple[float, float, float, float]] = []  # (x, z, y_top, half extent) for spheres to rest on
    for _ in range(int(rng.integers(5, 11))):  # boxes and tables on the floor
        for _try in range(20):
            half = np.array([rng.uniform(0.2, 0.7), rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.7)])
            x, z = rng.uniform(0, dims[0]), rng.uniform(0, dims[2])
            if free(x, z, float(math.hypot(half[0], half[2]))):
                break
        else:
            continue
        yaw = 0.0 if rng.random() < 0.5 else float(rng.uniform(-0.8, 0.8))
        mat = _material(rng)
        if rng.random() < 0.3:  # table: a top on four legs, all sharing the yaw about the centre
            top_y = 2 * half[1] + rng.uniform(0.2, 0.3)
            prims.append(_bound(Prim("box", np.array([x, top_y - 0.025, z]), np.array([half[0], 0.025, half[2]]),
                                     yaw, mat)))
            c, s = math.cos(yaw), math.sin(yaw)
            for lx, lz in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
                ox, oz = lx * (half[0] - 0.05), lz * (half[2] - 0.05)
                px, pz = x + c * ox + s * oz, z - s * ox + c * oz
                prims.append(_bound(Prim("box", np.array([px, (top_y - 0.05) / 2, pz]),
                                         np.array([0.03, (top_y - 0.05) / 2, 0.03]), yaw, mat)))
            tops.append((x, z, top_y, min(half[0], half[2])))
        else:
            prims.append(_bound(Prim("box", np.array([x, half[1], z]), half, yaw, mat)))
            tops.append((x, z, 2 * half[1], min(half[0], half[2])))
    for _ in range(int(rng.integers(1, 5))):  # cylinders standing on the floor
        r, hgt = rng.uniform(0.1, 0.35), rng.uniform(0.3, 2.2)
        for _try in range(20):
            x, z = rng.uniform(0, dims[0]), rng.uniform(0, dims[2])
            if free(x, z, r):
                prims.append(_bound(Prim("cyl", np.array([x, 0.0, z]), np.array([r, hgt]), 0.0, _material(rng))))
                break
    for _ in range(int(rng.integers(1, 5))):  # spheres on box tops or on the floor
        r = rng.uniform(0.1, 0.35)
        if tops and rng.random() < 0.6:
            x, z, y, hx = tops[int(rng.integers(len(tops)))]
            if hx >= r * 0.5:
                prims.append(_bound(Prim("sphere", np.array([x, y + r, z]), np.array([r]), 0.0, _material(rng))))
                continue
        for _try in range(20):
            x, z = rng.uniform(0, dims[0]), rng.uniform(0, dims[2])
            if free(x, z, r):
                prims.append(_bound(Prim("sphere", np.array([x, r, z]), np.array([r]), 0.0, _material(rng))))
                break
    for _ in range(int(rng.integers(1, 4))):  # thin panels (pictures, boards) on the walls
        axis = int(rng.integers(2)) * 2  # 0: on an x wall, 2: on a z wall
        side = int(rng.integers(2))
        w, hh = rng.uniform(0.3, 0.9), rng.uniform(0.25, 0.6)
        along = rng.uniform(w + 0.1, dims[2 - axis] - w - 0.1)
        centre = np.zeros(3)
        centre[axis] = 0.02 if side == 0 else dims[axis] - 0.02
        centre[2 - axis] = along
        centre[1] = rng.uniform(1.0, dims[1] - hh - 0.2)
        half = np.zeros(3)
        half[axis], half[2 - axis], half[1] = 0.02, w, hh
        prims.append(_bound(Prim("box", centre, half, 0.0, _material(rng))))

    # shift=texture switches a fraction of the surfaces: the room shell first (it fills most of every view, so
    # any strength > 0 shows), then the objects, each group in a random order
    mats = [walls[k] for k in rng.permutation(6)]
    objs = list({id(p.mat): p.mat for p in prims}.values())
    mats += [objs[k] for k in rng.permutation(len(objs))]
    for rank, m in enumerate(mats):
        m.rank = rank / len(mats)
    light = np.array([rng.uniform(0.25, 0.75) * dims[0], dims[1] - 0.25, rng.uniform(0.25, 0.75) * dims[2]])
    light_rgb = np.array([1.0, rng.uniform(0.85, 1.0), rng.uniform(0.7, 1.0)], np.float32)
    if rng.random() < 0.5:
        light_rgb = light_rgb[::-1].copy()  # a cool light instead of a warm one
    return Scene(dims, walls, prims, light, light_rgb * rng.uniform(1.4, 2.0), float(rng.uniform(0.18, 0.32)),
                 float(rng.uniform(55.0, 70.0)), path)


# ----------------------------------------------------------------------------------------------- camera
def intrinsics(fov_deg: float, height: int, width: int) -> np.ndarray:
    """Pinhole K for a horizontal field of view, square pixels, pixel centres at integer coordinates."""
    f = (width / 2) / math.tan(math.radians(fov_deg) / 2)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], np.float64)


def camera_pose(scene: Scene, step: int) -> tuple[np.ndarray, np.ndarray]:
    """(R world←camera with OpenCV axes x right, y down, z forward; camera centre) at step of the room's path."""
    p = scene.path
    th = p["th0"] + p["dir"] * p["speed"] * step
    pos = np.array([p["cx"] + p["rx"] * math.cos(th), p["h"] + 0.05 * math.sin(0.07 * step),
                    p["cz"] + p["rz"] * math.sin(th)])
    # look across the room (towards its centre) with a slow sway, so the far side and its furniture stay in view
    yaw = (math.atan2(p["cx"] - pos[0], p["cz"] - pos[2]) + p["yaw_off"]
           + p["yaw_amp"] * math.sin(p["yaw_w"] * step + p["yaw_ph"]))
    pitch = p["pitch0"] + p["pitch_amp"] * math.sin(0.045 * step + p["yaw_ph"])
    roll = p["roll_amp"] * math.sin(0.03 * step)
    fwd = np.array([math.cos(pitch) * math.sin(yaw), math.sin(pitch), math.cos(pitch) * math.cos(yaw)])
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    c, s = math.cos(roll), math.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, fwd], axis=1), pos


# ----------------------------------------------------------------------------------------------- ray casting
class _Rays:
    """Per-pixel world ray directions (camera-z = 1) and the running nearest hit."""

    def __init__(self, R: np.ndarray, origin: np.ndarray, K: np.ndarray, height: int, width: int):
        a = ((np.arange(width, dtype=np.float32) - K[0, 2]) / K[0, 0])[None, :]
        b = ((np.arange(height, dtype=np.float32) - K[1, 2]) / K[1, 1])[:, None]
        R32 = R.astype(np.float32)
        self.d = [R32[i, 0] * a + R32[i, 1] * b + R32[i, 2] for i in range(3)]  # each H×W
        self.inv = [1.0 / np.where(np.abs(d) < 1e-9, np.float32(1e-9), d) for d in self.d]
        self.o = origin.astype(np.float64)
        self.R, self.K, self.h, self.w = R, K, height, width
        self.t = np.full((height, width), np.inf, np.float32)
        self.id = np.full((height, width), -1, np.int16)
        self.face = np.zeros((height, width), np.int8)

    def rect(self, centre: np.ndarray, radius: float) -> tuple[slice, slice] | None:
        """Pixels that may see a bounding sphere (conservative), or None when it is fully off screen."""
        pc = self.R.T @ (centre - self.o)
        zmin, zmax = pc[2] - radius, pc[2] + radius
        if zmax <= _NEAR:
            return None
        zmin = max(zmin, _NEAR)  # hits nearer than _NEAR cannot happen (the path keeps clear of objects)
        us = [self.K[0, 2] + self.K[0, 0] * (pc[0] + sx) / z for sx in (-radius, radius) for z in (zmin, zmax)]
        vs = [self.K[1, 2] + self.K[1, 1] * (pc[1] + sy) / z for sy in (-radius, radius) for z in (zmin, zmax)]
        u0, u1 = max(0, int(math.floor(min(us)))), min(self.w, int(math.ceil(max(us))) + 1)
        v0, v1 = max(0, int(math.floor(min(vs)))), min(self.h, int(math.ceil(max(vs))) + 1)
        if u0 >= u1 or v0 >= v1:
            return None
        return slice(v0, v1), slice(u0, u1)

    def commit(self, sl: tuple[slice, slice], t: np.ndarray, pid: int, face: np.ndarray | int) -> None:
        cur = self.t[sl]
        win = t < cur
        cur[win] = t[win]
        self.id[sl][win] = pid
        self.face[sl][win] = face[win] if isinstance(face, np.ndarray) else face


def _cast_room(rays: _Rays, dims: np.ndarray) -> None:
    """Exit point of the closed room; face = 2·axis + (1 if the + side)."""
    ts = []
    for ax in range(3):
        d, inv, o = rays.d[ax], rays.inv[ax], rays.o[ax]
        ts.append(np.where(d > 0, np.float32(dims[ax] - o) * inv, np.float32(-o) * inv))
    t = np.minimum(np.minimum(ts[0], ts[1]), ts[2])
    ax = np.where(ts[0] <= np.minimum(ts[1], ts[2]), 0, np.where(ts[1] <= ts[2], 1, 2)).astype(np.int8)
    side = np.choose(ax, [rays.d[0] > 0, rays.d[1] > 0, rays.d[2] > 0]).astype(np.int8)
    rays.t[:] = t
    rays.face[:] = 2 * ax + side
    rays.id[:] = -1


def _cast_box(rays: _Rays, p: Prim, pid: int, sl: tuple[slice, slice]) -> None:
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    rel = rays.o - p.center
    ol = (c * rel[0] - s * rel[2], rel[1], s * rel[0] + c * rel[2])
    if p.yaw == 0.0:
        inv = [rays.inv[0][sl], rays.inv[1][sl], rays.inv[2][sl]]
    else:
        dx, dz = rays.d[0][sl], rays.d[2][sl]
        dlx, dlz = c * dx - s * dz, s * dx + c * dz
        inv = [1.0 / np.where(np.abs(dlx) < 1e-9, np.float32(1e-9), dlx), rays.inv[1][sl],
               1.0 / np.where(np.abs(dlz) < 1e-9, np.float32(1e-9), dlz)]
    tn, tf = [], []
    for ax in range(3):
        t1 = np.float32(-p.size[ax] - ol[ax]) * inv[ax]
        t2 = np.float32(p.size[ax] - ol[ax]) * inv[ax]
        tn.append(np.minimum(t1, t2))
        tf.append(np.maximum(t1, t2))
    near = np.maximum(np.maximum(tn[0], tn[1]), tn[2])
    far = np.minimum(np.minimum(tf[0], tf[1]), tf[2])
    hit = (near <= far) & (near > _EPS)
    face = np.where(tn[0] >= np.maximum(tn[1], tn[2]), 0, np.where(tn[1] >= tn[2], 1, 2)).astype(np.int8)
    rays.commit(sl, np.where(hit, near, np.float32(np.inf)), pid, face)


def _cast_sphere(rays: _Rays, p: Prim, pid: int, sl: tuple[slice, slice]) -> None:
    oc = rays.o - p.center
    dx, dy, dz = rays.d[0][sl], rays.d[1][sl], rays.d[2][sl]
    a = dx * dx + dy * dy + dz * dz
    b = dx * np.float32(oc[0]) + dy * np.float32(oc[1]) + dz * np.float32(oc[2])
    disc = b * b - a * np.float32(oc @ oc - p.size[0] ** 2)
    t = (-b - np.sqrt(np.maximum(disc, 0))) / a
    rays.commit(sl, np.where((disc >= 0) & (t > _EPS), t, np.float32(np.inf)), pid, 0)


def _cast_cyl(rays: _Rays, p: Prim, pid: int, sl: tuple[slice, slice]) -> None:
    r, hgt = p.size
    oc = rays.o - p.center
    dx, dy, dz = rays.d[0][sl], rays.d[1][sl], rays.d[2][sl]
    a = np.maximum(dx * dx + dz * dz, np.float32(1e-12))
    b = dx * np.float32(oc[0]) + dz * np.float32(oc[2])
    disc = b * b - a * np.float32(oc[0] ** 2 + oc[2] ** 2 - r * r)
    t_side = (-b - np.sqrt(np.maximum(disc, 0))) / a
    y = np.float32(oc[1]) + t_side * dy
    side_ok = (disc >= 0) & (t_side > _EPS) & (y >= 0) & (y <= hgt)
    t = np.where(side_ok, t_side, np.float32(np.inf))
    cap_y = hgt if oc[1] > hgt else (0.0 if oc[1] < 0 else None)  # the one cap the camera can see
    face: np.ndarray | int = 0
    if cap_y is not None:
        tc = np.float32(cap_y - oc[1]) * rays.inv[1][sl]
        cx, cz = np.float32(oc[0]) + tc * dx, np.float32(oc[2]) + tc * dz
        cap_ok = (tc > _EPS) & (cx * cx + cz * cz <= r * r) & (tc < t)
        t = np.where(cap_ok, tc, t)
        face = cap_ok.astype(np.int8)
    rays.commit(sl, t, pid, face)


_CAST = {"box": _cast_box, "sphere": _cast_sphere, "cyl": _cast_cyl}


# ----------------------------------------------------------------------------------------------- textures
@functools.lru_cache(maxsize=1)
def _noise_tile() -> np.ndarray:
    """A 256×256 periodic random lattice, flattened, with one extra row and column so i+1 needs no wrap."""
    tile = np.random.default_rng(12345).random((256, 256)).astype(np.float32)
    return np.pad(tile, ((0, 1), (0, 1)), mode="wrap").reshape(-1)


def _vnoise(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Smooth periodic value noise in [0, 1] with a unit lattice."""
    tile = _noise_tile()
    s0, t0 = np.floor(s), np.floor(t)
    fs, ft = s - s0, t - t0
    fs, ft = fs * fs * (3 - 2 * fs), ft * ft * (3 - 2 * ft)
    i00 = (t0.astype(np.int32) & 255) * 257 + (s0.astype(np.int32) & 255)
    a, b = tile[i00], tile[i00 + 1]
    c, d = tile[i00 + 257], tile[i00 + 258]
    top = a + (b - a) * fs
    return top + (c + (d - c) * fs - top) * ft


def _fbm(s: np.ndarray, t: np.ndarray) -> np.ndarray:
    return 0.65 * _vnoise(s, t) + 0.35 * _vnoise(2.03 * s + 17.0, 2.03 * t + 5.0)


def _pattern(family: str, s: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mix weight in [0, 1] between a material's two colours; (s, t) already in texture periods."""
    if family == "checker":
        return ((np.floor(s) + np.floor(t)) % 2).astype(np.float32)
    if family == "stripes":
        return ((s - np.floor(s)) < 0.5).astype(np.float32)
    if family == "noise":
        return _fbm(4 * s, 4 * t)
    if family == "wood":
        ring = 6 * s + 3 * _vnoise(0.7 * s, 12 * t)
        return (np.abs((ring - np.floor(ring)) - 0.5) * 2) ** 2
    if family == "bricks":
        row = np.floor(2 * t)
        bs = s + 0.5 * (row % 2)
        mortar = ((bs - np.floor(bs)) < 0.06) | ((2 * t - row) < 0.1)
        return np.where(mortar, np.float32(1.0), 0.2 * _vnoise(8 * s, 8 * t)).astype(np.float32)
    if family == "dots":
        fs, ft = s * 3 - np.floor(s * 3) - 0.5, t * 3 - np.floor(t * 3) - 0.5
        return (fs * fs + ft * ft < 0.09).astype(np.float32)
    if family == "marble":
        return (0.5 + 0.5 * np.sin(3 * s + 8 * _fbm(s, t))) ** 3
    if family == "tiles":
        a, b = (s + t) * 2, (s - t) * 2
        return (((a - np.floor(a)) < 0.08) | ((b - np.floor(b)) < 0.08)).astype(np.float32)
    raise ValueError(f"unknown texture family '{family}'")


def _albedo(m: Material, s: np.ndarray, t: np.ndarray, alt: bool, out: np.ndarray, idx: np.ndarray) -> None:
    """Linear albedo at surface coordinates (s, t) in metres, written to out[:, idx] (out is 3×N)."""
    c, si = np.float32(math.cos(m.angle)), np.float32(math.sin(m.angle))
    inv = np.float32(1 / m.scale)
    u = (c * s - si * t) * inv + m.offset[0]
    v = (si * s + c * t) * inv + m.offset[1]
    wgt = _pattern(m.alt_family if alt else m.family, u, v)
    grain = np.float32(0.88) + np.float32(0.24) * _vnoise(u * np.float32(7.3), v * np.float32(7.3))
    for i in range(3):  # a little variation (grain) on every surface
        out[i, idx] = (m.c1[i] + (m.c2[i] - m.c1[i]) * wgt) * grain


# ----------------------------------------------------------------------------------------------- shading
Vec3 = tuple  # three equally shaped float32 arrays (x, y, z): components kept apart so every op is contiguous


def _surface(scene: Scene, pid: int, face: np.ndarray, P: Vec3) -> tuple[Material, Vec3 | tuple[float, float, float],
                                                                       np.ndarray, np.ndarray]:
    """Material, normal (arrays, or one constant for a flat wall) and (s, t) surface coordinates in metres."""
    px, py, pz = P
    if pid < 0:  # room: face = 2·axis + side (all pixels of a group share it)
        f = int(face[0])
        ax, side = f // 2, f % 2
        n = [0.0, 0.0, 0.0]
        n[ax] = -1.0 if side else 1.0  # facing into the room
        s, t = [(pz, py), (px, pz), (px, py)][ax]
        return scene.walls[f], tuple(n), s, t
    p = scene.prims[pid]
    cx, cy, cz = (np.float32(v) for v in p.center)
    rx, ry, rz = px - cx, py - cy, pz - cz
    if p.kind == "sphere":
        inv_r = np.float32(1 / p.size[0])
        return p.mat, (rx * inv_r, ry * inv_r, rz * inv_r), np.arctan2(rx, rz) * np.float32(p.size[0]), py
    if p.kind == "cyl":
        r = np.float32(p.size[0])
        cap = face > 0
        cap_n = np.where(ry > p.size[1] / 2, np.float32(1), np.float32(-1))  # top or bottom cap
        zero = np.float32(0)
        n = (np.where(cap, zero, rx / r), np.where(cap, cap_n, zero), np.where(cap, zero, rz / r))
        return p.mat, n, np.where(cap, rx, np.arctan2(rx, rz) * r), np.where(cap, rz, ry)
    c, si = np.float32(math.cos(p.yaw)), np.float32(math.sin(p.yaw))
    lx, lz = c * rx - si * rz, si * rx + c * rz  # box-local hit point
    nlx = np.where(face == 0, np.sign(lx), 0).astype(np.float32)
    nly = np.where(face == 1, np.sign(ry), 0).astype(np.float32)
    nlz = np.where(face == 2, np.sign(lz), 0).astype(np.float32)
    n = (c * nlx + si * nlz, nly, -si * nlx + c * nlz)
    s = np.where(face == 0, lz, lx)
    t = np.where(face == 1, lz, ry)
    return p.mat, n, s, t


def _shade(scene: Scene, rays: _Rays, texture_strength: float) -> np.ndarray:
    """Linear RGB H×W×3: albedo · (ambient + Lambert from the point light with soft falloff)."""
    h, w = rays.h, rays.w
    t = rays.t.reshape(-1)
    P = tuple(np.float32(rays.o[i]) + t * rays.d[i].reshape(-1) for i in range(3))
    ids = rays.id.reshape(-1)
    faces = rays.face.reshape(-1)
    key = np.where(ids < 0, faces.astype(np.int16) - 6, ids)  # room faces are −6..−1
    order = np.argsort(key, kind="stable")  # int16: a radix sort
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    alb = np.empty((3, h * w), np.float32)
    nrm = np.empty((3, h * w), np.float32)
    for idx in np.split(order, bounds):
        k = int(key[idx[0]])
        mat, n, s, tt = _surface(scene, k if k >= 0 else -1, faces[idx], tuple(c[idx] for c in P))
        for i in range(3):
            nrm[i, idx] = n[i]
        _albedo(mat, s, tt, mat.rank < texture_strength, alb, idx)
    lx, ly, lz = (np.float32(scene.light[i]) - P[i] for i in range(3))
    dist2 = lx * lx + ly * ly + lz * lz
    lam = np.maximum(nrm[0] * lx + nrm[1] * ly + nrm[2] * lz, 0) / (np.sqrt(dist2) * (1 + dist2 / np.float32(9)))
    out = np.empty((h, w, 3), np.float32)
    for i in range(3):
        out[..., i] = (alb[i] * (np.float32(scene.ambient) + lam * np.float32(scene.light_rgb[i]))).reshape(h, w)
    return out


# ----------------------------------------------------------------------------------------------- shifts
def _apply_shift(lin: np.ndarray, rng_m: np.ndarray, shift: str, strength: float,
                 rng: np.random.Generator, cast_rng: np.random.Generator) -> np.ndarray:
    """Display RGB in [0, 1] from linear RGB, with the RGB-only domain shift applied."""
    import cv2

    if shift == "fog":  # in linear light: attenuation along the ray plus grey airlight
        T = np.exp(-0.45 * strength * rng_m)[..., None]
        lin = lin * T + np.float32(0.55) * (1 - T)
    img = np.clip(lin, 0, 1) ** (1 / 2.2)
    if shift == "night":
        img = (img * (1 - 0.8 * strength)) ** (1 + 1.2 * strength)
        sigma = np.sqrt(np.float32(0.0004 + 0.02 * strength) * img + (0.01 + 0.04 * strength) ** 2)
        img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    elif shift == "color":
        gains = 1 + strength * 0.6 * np.clip(cast_rng.normal(0, 1, 3), -1.5, 1.5)
        ang = strength * cast_rng.uniform(0.3, 1.0) * math.pi / 3 * cast_rng.choice([-1, 1])
        k = np.ones(3) / math.sqrt(3)  # Rodrigues rotation about the grey axis = a hue rotation
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        M = np.eye(3) + math.sin(ang) * Kx + (1 - math.cos(ang)) * Kx @ Kx
        img = img @ (M * gains[:, None]).T.astype(np.float32)
    elif shift == "blur":
        sigma = (0.5 + 3.5 * strength) * img.shape[1] / 320
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    elif shift == "noise":
        img = img + np.float32(0.2 * strength) * rng.standard_normal(img.shape, dtype=np.float32)
        u = rng.random(img.shape[:2])
        frac = 0.06 * strength
        img[u < frac / 2] = 0
        img[(u >= frac / 2) & (u < frac)] = 1
    return img


# ----------------------------------------------------------------------------------------------- public API
def check_shift(shift: str, strength: float) -> None:
    if shift not in SHIFTS:
        raise ValueError(f"unknown shift '{shift}' (expected one of {', '.join(SHIFTS)})")
    if not 0 <= strength <= 1:
        raise ValueError(f"shift strength must be in [0, 1], got {strength}")


def render_frame(seed: int, index: int, height: int, width: int, shift: str = "none",
                 strength: float = 0.6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame `index` of synthetic stream `seed`: (rgb uint8 H×W×3, z-depth float32 H×W metres, K float64 3×3)."""
    check_shift(shift, strength)
    rgb, depth, K, _ = _render(seed, index, height, width, shift, strength)
    return rgb, depth, K


def _render(seed: int, index: int, height: int, width: int, shift: str,
            strength: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    if index < 0:
        raise ValueError(f"frame index must be >= 0, got {index}")
    scene_id, step = divmod(int(index), SCENE_LEN)
    scene = make_scene(seed, scene_id)
    K = intrinsics(scene.fov_deg, height, width)
    R, pos = camera_pose(scene, step)
    rays = _Rays(R, pos, K, height, width)
    _cast_room(rays, scene.dims)
    for pid, p in enumerate(scene.prims):
        sl = rays.rect(p.bcenter, p.radius)
        if sl is not None:
            _CAST[p.kind](rays, p, pid, sl)
    lin = _shade(scene, rays, strength if shift == "texture" else -1.0)
    rng_m = rays.t * np.sqrt(rays.d[0] ** 2 + rays.d[1] ** 2 + rays.d[2] ** 2)  # range along the ray, for fog
    rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, int(index), 0xF00D])
    cast_rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, scene_id, 0xCA57])
    img = _apply_shift(lin, rng_m, shift, strength, rng, cast_rng)
    rgb = (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)
    depth = np.where(np.isfinite(rays.t), rays.t, 0).astype(np.float32)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, pos
    # pose: world←camera 4×4 (OpenCV camera axes, world y up) as lists, so meta stays JSON-friendly
    return rgb, depth, K, {"scene": scene_id, "step": step, "pose": pose.tolist()}


class SyntheticSource(RecordedSource):
    """A generated stream; rendered at the requested size (default 240×320), sparse points sampled from gt."""

    native_sparse = False
    default_sparse = "harris"
    query_keys = BASE_QUERY_KEYS + ("shift", "strength")

    def __init__(self, uri: SourceURI):
        if uri.path not in ("indoor", ""):
            raise SourceError(f"{uri.raw}: unknown synthetic scene '{uri.path}' (expected: indoor)")
        super().__init__(uri)
        spec = uri.query.get("frames")
        self._n = DEFAULT_FRAMES if spec is None or ":" in spec else uri.int("frames")
        if self._n is None or self._n <= 0:
            raise SourceError(f"{uri.raw}: frames must be a positive count or START:STOP[:STEP], got '{spec}'")
        self.shift = uri.query.get("shift", "none").lower()
        self.strength = uri.float("strength", 0.6)
        try:
            check_shift(self.shift, self.strength)
        except ValueError as exc:
            raise SourceError(f"{uri.raw}: {exc}") from None
        self.hw = self._size or DEFAULT_SIZE

    def _count(self) -> int:
        return self._n

    def _read(self, i: int) -> Frame:
        rgb, depth, K, meta = _render(self._seed, i, *self.hw, self.shift, self.strength)
        meta.update(shift=self.shift, strength=self.strength)
        return Frame(rgb, np.zeros_like(depth), depth, K, i / FPS, self.uri.raw, i, meta)


def open_source(uri: SourceURI) -> SyntheticSource:
    return SyntheticSource(uri)


def bench(height: int, width: int, frames: int, shift: str, seed: int = 0) -> float:
    """Frames per second of `render_frame` (cold start excluded), over frames spread across two rooms."""
    render_frame(seed, 0, height, width, shift)
    t0 = time.perf_counter()
    for i in range(frames):
        render_frame(seed, (i * 2 * SCENE_LEN) // frames, height, width, shift)
    return frames / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m proxytta_edge.adapters.synthetic", description=__doc__.splitlines()[0])
    ap.add_argument("--bench", action="store_true", help="print rendering frames/s")
    ap.add_argument("--size", default="240x320")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--shift", default="none", choices=SHIFTS)
    ap.add_argument("--save", metavar="PNG", help="write frame 0 (rgb | depth) to this file")
    args = ap.parse_args(argv)
    h, w = (int(x) for x in args.size.lower().split("x"))
    if args.save:
        import cv2

        rgb, depth, _ = render_frame(0, 0, h, w, args.shift)
        d8 = cv2.applyColorMap((np.clip(depth / 8, 0, 1) * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
        cv2.imwrite(args.save, np.concatenate([rgb[..., ::-1], d8], 1))
    if args.bench or not args.save:
        import cv2

        cv2.setNumThreads(1)  # one core, as the docstring figure says
        fps = bench(h, w, args.frames, args.shift)
        print(f"synthetic {h}x{w} shift={args.shift}: {fps:.1f} frames/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
