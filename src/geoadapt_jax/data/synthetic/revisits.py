"""Changes between runs of one world: what really differs when a place is revisited.

Real revisits of a place differ in more than the platform's path: trees sway, grow, fall and
are replaced, the foliage follows the seasons, vehicles and people come and go, the ground's
surface (litter, mud, branches) changes, the sensor is re-mounted a few centimetres and a
degree off, and the path keeps to another line of the track. `RevisitChanges` names which of
these groups a world applies; each group draws from a random stream of its own, seeded by the
world's seed and the run, so switching one group on or off leaves the others' draws alone and
generation stays deterministic for a seed. The preset "v1" applies none of them: the worlds of
generator version 1 (only its small per-run jitter of parked cars, bushes and crowns).

Groups and what they model (magnitudes are the module constants below; docs/synthetic.md,
"Changes between runs", gives the sources):

  trees     wind sway (tilt about the base), trunk displacement (irregular stems seen from
            another side), growth, fallen trees (lying on the ground in the forest, removed in
            town) and new saplings (forest);
  seasons   runs a season apart; porous foliage (beams pass through gaps), deciduous crowns
            bare in leaf-off, crown and bush size, bushes dying back, and the forest's seasonal
            ground layer of ferns and herbs drawn afresh each run (`porosity_for_run`);
  vehicles  oncoming traffic and pedestrians on the sidewalks (urban), pedestrians (campus);
  ground    small-scale relief of the forest floor and fallen branches (forest);
  sensor    mounting height and tilt (in the poses, so ground truth stays exact), range noise
            and dropout of returns (drawn in `trajectory.make_runs`, applied by the caster);
  lateral   the run's own line within the lane or track, varying along the run
            (`trajectory.make_runs`).

This module only computes per-run scenes, ground and offsets; it does not cast rays or write.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from geoadapt_jax.data.synthetic.primitives import (
    BUSH, CANOPY, CLUTTER, CYLINDER, ELLIPSOID, BOX, FERN, MATERIAL_IDS, PEDESTRIAN, TRAFFIC, TREE_NEW, Primitives,
    Terrain, rot_y, rot_z,
)

GROUPS = ("trees", "seasons", "vehicles", "ground", "sensor", "lateral")

# trees
SWAY_SD_DEG, SWAY_MAX_DEG = 0.6, 2.0  # tilt about the trunk base, per run
TRUNK_SHIFT_SD, TRUNK_SHIFT_MAX = 0.05, 0.15  # metres, trunk base displacement per run
GROWTH_PER_RUN = 0.02  # at most 2% taller (and wider crowns) per run interval; rate per tree
FALL_PER_RUN = 0.02  # probability that a standing tree falls before the next run
SAPLING_DENSITY = 0.003  # per m^2 within SAPLING_WIDTH m of the route (forest)
SAPLING_WIDTH = 40.0
SAPLING_APPEAR = 0.35  # geometric: run at which a sapling first stands (0, 1, 2, ...)
# seasons: runs a season apart; each run's leafiness follows its date (1 mid-July, 0 mid-January)
RUN_INTERVAL_DAYS = 91.0  # instead of version 1's 7
LEAF_PEAK_DOY = 196.0
DECIDUOUS = 0.7  # share of broadleaf crowns that drop their leaves
LEAF_OUT = (0.15, 0.6)  # a deciduous crown is in leaf when the run's leafiness exceeds its threshold
POROSITY = {"leaf": 0.25, "bare": 0.92, "conifer": 0.2, "bush": 0.3, "bush_bare": 0.7}  # gap fractions
BROADLEAF_CROWN = (0.85, 1.0)  # in-leaf crown scale from leafiness 0 to 1
CONIFER_CROWN = (0.97, 1.03)
BUSH_SCALE = (0.7, 1.1)
BUSH_DIEBACK = 0.3  # extra share of bushes gone in leaf-off
# The seasonal ground layer (ferns, tussocks, herbs; forest): drawn afresh each run, denser in leaf.
FERN_DENSITY = 0.18  # per m^2 at full leaf (x (0.5 + 0.5 leafiness)), within FERN_WIDTH m of the route
FERN_WIDTH = 20.0
FERN_HEIGHT, FERN_RADIUS = (0.5, 1.5), (0.3, 1.0)  # metres
FERN_POROSITY = 0.4
# vehicles
TRAFFIC_SPACING = 35.0  # metres of route per oncoming vehicle (urban)
PEDESTRIAN_SPACING = {"urban": 25.0, "campus": 20.0}
# ground (forest)
GROUND_AMP, GROUND_WAVELENGTH, GROUND_TERMS = 0.03, (6.0, 20.0), 4  # metres, per term
BRANCH_DENSITY, BRANCH_WIDTH = 0.004, 15.0  # per m^2 within BRANCH_WIDTH m of the route
# sensor
MOUNT_HEIGHT_SD, MOUNT_HEIGHT_MAX = 0.05, 0.10  # metres
MOUNT_TILT_SD_DEG, MOUNT_TILT_MAX_DEG = 1.0, 2.5  # roll and pitch
RANGE_NOISE_SCALE = (1.0, 1.5)  # x the sensor's range noise
EXTRA_DROPOUT = (0.0, 0.05)  # share of returns lost on top of the sensor's dropout
# lateral: metres, a constant per run plus a part that varies along the run (correlated over
# LATERAL_CORR scans), clipped to the world's drivable line (metres towards the run's own side
# of the route centreline, see LATERAL_LIMITS).
LATERAL_RUN_SD, LATERAL_ALONG_SD, LATERAL_CORR = 0.35, 0.35, 30.0
LATERAL_LIMITS = {"urban": (0.3, 2.0), "campus": (-0.5, 2.0), "forest": (-1.0, 1.0)}

_STREAM = {g: i + 1 for i, g in enumerate(GROUPS)}


@dataclasses.dataclass(frozen=True)
class RevisitChanges:
    """Which groups of changes between runs a world applies (a subset of `GROUPS`, in order)."""

    groups: tuple[str, ...] = GROUPS

    def __post_init__(self):
        bad = [g for g in self.groups if g not in GROUPS]
        if bad:
            raise ValueError(f"unknown revisit change group(s) {bad}; expected a subset of {GROUPS}")
        object.__setattr__(self, "groups", tuple(g for g in GROUPS if g in self.groups))

    @property
    def name(self) -> str:
        """"v1" (none), "realistic" (all) or the groups joined by "+" (e.g. "trees+sensor")."""
        if not self.groups:
            return "v1"
        return "realistic" if self.groups == GROUPS else "+".join(self.groups)

    def has(self, group: str) -> bool:
        return group in self.groups


PRESETS = {"v1": RevisitChanges(()), "none": RevisitChanges(()), "realistic": RevisitChanges(GROUPS)}
PRESET_CHOICES = ("realistic", "v1", "none")


def get_revisit_changes(spec: str | RevisitChanges | None) -> RevisitChanges:
    """A preset name ("realistic", the default; "v1" or "none": generator version 1), groups
    joined by "+" or "," ("trees+sensor"), or a `RevisitChanges`."""
    if spec is None:
        return PRESETS["realistic"]
    if isinstance(spec, RevisitChanges):
        return spec
    if not isinstance(spec, str):
        raise TypeError(f"revisit_changes must be a string or RevisitChanges, got {type(spec).__name__}")
    if spec in PRESETS:
        return PRESETS[spec]
    parts = [p.strip() for p in spec.replace(",", "+").split("+") if p.strip()]
    bad = [p for p in parts if p not in GROUPS]
    if not parts or bad:
        raise ValueError(f"unknown revisit_changes {spec!r}: expected one of {PRESET_CHOICES} or groups of "
                         f"{GROUPS} joined by '+'")
    return RevisitChanges(tuple(parts))


def _rng(world, run: int, group: str) -> np.random.Generator:
    """The per-run stream of one group (independent of every other group and run)."""
    return np.random.default_rng([world.seed, 7919, run, _STREAM[group]])


def _world_rng(world, group: str, k: int = 0) -> np.random.Generator:
    """A stream fixed for the world (properties that persist over runs: growth rates, fall runs)."""
    return np.random.default_rng([world.seed, 7920, _STREAM[group], k])


def _axis_rot(v: np.ndarray) -> np.ndarray:
    """[n, 3, 3] rotations by rotation vectors v [n, 3] (radians), Rodrigues' formula."""
    theta = np.linalg.norm(v, axis=1)
    k = v / np.where(theta > 0, theta, 1.0)[:, None]
    kx = np.zeros((len(v), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx = kx - kx.transpose(0, 2, 1)
    s, c = np.sin(theta)[:, None, None], np.cos(theta)[:, None, None]
    return np.eye(3) + s * kx + (1 - c) * (kx @ kx)


def _route_points(route: np.ndarray, step: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """Points [n, 2] every `step` m along the route and their unit tangents [n, 2]."""
    pts, tan = [], []
    for a, b in zip(route[:-1], route[1:]):
        seg = np.linalg.norm(b - a)
        if seg <= 0:
            continue
        n = max(int(np.ceil(seg / step)), 1)
        pts.append(a + (b - a) * (np.arange(n) / n)[:, None])
        tan.append(np.broadcast_to((b - a) / seg, (n, 2)))
    return np.concatenate(pts), np.concatenate(tan)


def _arc_samples(route: np.ndarray, rng, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Poisson positions (mean `spacing` m apart) along the route: points [n, 2], tangents [n, 2]."""
    pts, tan = _route_points(route, 1.0)
    keep = rng.random(len(pts)) < 1.0 / spacing
    return pts[keep], tan[keep]


class _Extra:
    """Primitives appended to a run's scene (columns as in `Primitives`)."""

    def __init__(self):
        self.parts = []

    def add(self, kind, center, half, rot, material, change):
        n = len(center)
        if n:
            self.parts.append((np.asarray(center, np.float64), np.asarray(rot, np.float64),
                               np.asarray(half, np.float64), np.full(n, kind, np.int32),
                               np.full(n, MATERIAL_IDS[material], np.int32), np.full(n, change, np.int8)))

    def append_to(self, prims: Primitives, valid: np.ndarray) -> tuple[Primitives, np.ndarray]:
        if not self.parts:
            return prims, valid
        cols = [np.concatenate([a] + [p[i] for p in self.parts]) for i, a in enumerate(prims)]
        return Primitives(*cols), np.concatenate([valid, np.ones(len(cols[0]) - prims.count, bool)])


def scene_for_run(world, run: int, prims: Primitives, valid: np.ndarray) -> tuple[Primitives, np.ndarray]:
    """Applies `world.changes` to run `run`'s scene (prims, valid: the version-1 per-run scene).

    Returns (primitives, [P'] bool present): the base primitives first, in their order (changed
    in place), then those the run adds (saplings, traffic, pedestrians, branches), P' >= P.
    """
    ch = world.changes
    if not ch.groups:
        return prims, valid
    center, rot, half, valid = prims.center.copy(), prims.rot.copy(), prims.half.copy(), valid.copy()
    extra = _Extra()
    trunk = np.flatnonzero((prims.kind == CYLINDER) & (prims.material == MATERIAL_IDS["bark"]))
    crown = np.flatnonzero(prims.change == CANOPY)
    # Each crown sits on its trunk's top (worlds._tree): find its trunk by the top's position.
    axis = prims.rot[trunk][:, :, 2]
    top = prims.center[trunk] + axis * prims.half[trunk, 2:3]
    owner = np.full(len(crown), -1)
    if len(trunk) and len(crown):
        d, k = cKDTree(top[:, :2]).query(prims.center[crown, :2])
        owner = np.where(d < 1e-6, k, -1)
    if ch.has("trees"):
        _trees(world, run, prims, trunk, crown, owner, center, rot, half, valid, extra)
    if ch.has("seasons"):
        _seasons(world, run, prims, crown, center, half, valid)
        if world.name == "forest":
            _ferns(world, run, extra)
    if ch.has("vehicles") and world.name in PEDESTRIAN_SPACING:
        _vehicles(world, run, extra)
    if ch.has("ground") and world.name == "forest":
        _branches(world, run, extra)
    return extra.append_to(prims._replace(center=center, rot=rot, half=half), valid)


def _trees(world, run, prims, trunk, crown, owner, center, rot, half, valid, extra):
    rng = _rng(world, run, "trees")
    n = len(trunk)
    # Draw every array whatever its size so the streams do not depend on each other.
    sway = np.deg2rad(rng.normal(0.0, SWAY_SD_DEG, (n, 2)))
    shift = np.clip(rng.normal(0.0, TRUNK_SHIFT_SD, (n, 2)), -TRUNK_SHIFT_MAX, TRUNK_SHIFT_MAX)
    fall_dir = rng.uniform(-np.pi / 3, np.pi / 3, n)
    persistent = _world_rng(world, "trees")
    rate = persistent.uniform(0.0, GROWTH_PER_RUN, n)
    fall_run = persistent.geometric(FALL_PER_RUN, n)  # >= 1: every tree stands in run 0
    mag = np.linalg.norm(sway, axis=1)
    sway *= (np.minimum(mag, np.deg2rad(SWAY_MAX_DEG)) / np.where(mag > 0, mag, 1.0))[:, None]
    r_sway = _axis_rot(np.concatenate([sway, np.zeros((n, 1))], 1))
    grow = 1.0 + rate * run
    axis = prims.rot[trunk][:, :, 2]
    hz = prims.half[trunk, 2]
    base = prims.center[trunk] - axis * hz[:, None]
    base[:, :2] += shift
    new_axis = np.einsum("nij,nj->ni", r_sway, axis)
    new_hz = hz * grow
    center[trunk] = base + new_axis * new_hz[:, None]
    rot[trunk] = r_sway @ prims.rot[trunk]
    half[trunk, 2] = new_hz
    new_top = base + new_axis * (2 * new_hz)[:, None]
    old_top = prims.center[trunk] + axis * hz[:, None]
    has = owner >= 0
    c, o = crown[has], owner[has]
    off = prims.center[c] - old_top[o]
    center[c] = new_top[o] + np.einsum("nij,nj->ni", r_sway[o], off) * grow[o, None]
    rot[c] = r_sway[o] @ prims.rot[c]
    half[c] *= grow[o, None]
    fallen = fall_run <= run
    if world.name == "forest":  # windthrow: the trunk lies on the ground, pointing away from the track
        pts, _ = _route_points(world.route)
        f = np.flatnonzero(fallen)
        xy = base[f, :2]
        _, k = cKDTree(pts).query(xy) if len(f) else (None, np.zeros(0, int))
        away = xy - pts[k]
        az = np.arctan2(away[:, 1], away[:, 0]) + fall_dir[f]
        length = 2 * new_hz[f]
        r = prims.half[trunk[f], 0]
        u = np.stack([np.cos(az), np.sin(az)], 1)
        z0 = world.terrain.height(xy) + r
        run_len = length
        for _ in range(3):  # the horizontal reach that keeps the trunk's length on a slope
            dz = world.terrain.height(xy + u * run_len[:, None]) + r - z0
            run_len = np.sqrt(np.maximum(length ** 2 - dz ** 2, (0.5 * length) ** 2))
        end = xy + u * run_len[:, None]
        vec = np.concatenate([end - xy, (world.terrain.height(end) + r - z0)[:, None]], 1)
        span = np.linalg.norm(vec, axis=1)
        elev = np.arcsin(vec[:, 2] / span)
        center[trunk[f]] = np.concatenate([xy, z0[:, None]], 1) + vec / 2
        half[trunk[f], 2] = span / 2
        rot[trunk[f]] = rot_z(az) @ rot_y(np.pi / 2 - elev)
    else:  # felled street and park trees are removed
        valid[trunk[fallen]] = False
    valid[crown[has][fallen[owner[has]]]] = False
    if world.name == "forest":
        _saplings(world, run, extra)


def _saplings(world, run, extra):
    rng = _world_rng(world, "trees", 1)
    route = world.route
    lo, hi = route.min(0) - SAPLING_WIDTH, route.max(0) + SAPLING_WIDTH
    m = rng.poisson(SAPLING_DENSITY * np.prod(hi - lo))
    xy = rng.uniform(lo, hi, (m, 2))
    appear = rng.geometric(SAPLING_APPEAR, m) - 1
    h0 = rng.uniform(1.5, 4.0, m)
    radius = rng.uniform(0.02, 0.06, m)
    rc = rng.uniform(0.4, 1.0, m)
    d, _ = cKDTree(_route_points(route)[0]).query(xy)
    keep = (d >= 2.0) & (d <= SAPLING_WIDTH) & (appear <= run)
    xy, h0, radius, rc, age = xy[keep], h0[keep], radius[keep], rc[keep], run - appear[keep]
    h = h0 * (1.0 + 0.15 * age)
    ground = world.terrain.height(xy)
    sink = 0.2
    n = len(xy)
    eye = np.broadcast_to(np.eye(3), (n, 3, 3))
    extra.add(CYLINDER, np.concatenate([xy, (ground + (h - sink) / 2)[:, None]], 1),
              np.stack([radius, radius, (h + sink) / 2], 1), eye, "bark", TREE_NEW)
    vc = 0.35 * h
    extra.add(ELLIPSOID, np.concatenate([xy, (ground + h - 0.6 * vc)[:, None]], 1), np.stack([rc, rc, vc], 1), eye,
              "foliage", TREE_NEW)


_DAY = 86400.0
EPOCH = 1.6e9  # seconds; the first run starts on this day (trajectory._EPOCH)


def run_day(changes: RevisitChanges, run: int) -> float:
    """Days from the first run's start to run `run`'s (a week apart in version 1, a season with "seasons")."""
    return run * (RUN_INTERVAL_DAYS if changes.has("seasons") else 7.0)


def leafiness(run: int) -> float:
    """The foliage of run `run`'s season, in [0, 1]: 1 at mid-July, 0 at mid-January (runs a season apart)."""
    doy = ((EPOCH / _DAY + run * RUN_INTERVAL_DAYS) % 365.25)
    return float(0.5 + 0.5 * np.cos(2 * np.pi * (doy - LEAF_PEAK_DOY) / 365.25))


def _crown_kinds(world, prims: Primitives, crown: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per crown: conifer [n] bool (tall, narrow), deciduous [n] bool, leaf-out threshold [n]."""
    conifer = prims.half[crown, 2] > prims.half[crown, :2].mean(1)
    rng = _world_rng(world, "seasons")
    deciduous = (rng.random(len(crown)) < DECIDUOUS) & ~conifer
    return conifer, deciduous, rng.uniform(*LEAF_OUT, len(crown))


def porosity_for_run(world, run: int, prims: Primitives) -> np.ndarray | None:
    """[P'] float, the chance that a ray passes through each of run `run`'s primitives (its
    `primitives_for_run`), or None when all are solid (the "seasons" group off).

    Foliage is not solid: a beam finds a gap through an in-leaf crown with `POROSITY["leaf"]`,
    through a bare deciduous crown (its branches only) with `POROSITY["bare"]`, through a bush
    with a chance between `POROSITY["bush"]` (full leaf) and `POROSITY["bush_bare"]` (leaf-off).
    """
    if not world.changes.has("seasons"):
        return None
    base = world.primitives
    out = np.zeros(prims.count, np.float32)
    crown = np.flatnonzero(base.change == CANOPY)
    conifer, deciduous, threshold = _crown_kinds(world, base, crown)
    leaf = leafiness(run)
    bare = deciduous & (leaf <= threshold)
    out[crown] = np.where(conifer, POROSITY["conifer"], np.where(bare, POROSITY["bare"], POROSITY["leaf"]))
    bush = np.flatnonzero(base.change == BUSH)
    out[bush] = POROSITY["bush_bare"] + (POROSITY["bush"] - POROSITY["bush_bare"]) * leaf
    new_crown = (prims.change == TREE_NEW) & (prims.kind == ELLIPSOID)
    out[new_crown] = POROSITY["leaf"]
    out[prims.change == FERN] = FERN_POROSITY
    return out


def _seasons(world, run, prims, crown, center, half, valid):
    rng = _rng(world, run, "seasons")
    leaf = leafiness(run)
    jitter = rng.uniform(0.95, 1.05, len(crown))
    conifer_s = rng.uniform(*CONIFER_CROWN, len(crown))
    bush = np.flatnonzero(prims.change == BUSH)
    gone = rng.random(len(bush)) < BUSH_DIEBACK * (1.0 - leaf)
    conifer = prims.half[crown, 2] > prims.half[crown, :2].mean(1)  # tall narrow crowns
    lo, hi = BROADLEAF_CROWN
    s = np.where(conifer, conifer_s, (lo + (hi - lo) * leaf) * jitter)
    half[crown] *= s[:, None]
    lo, hi = BUSH_SCALE
    bs = lo + (hi - lo) * leaf
    old = half[bush, 2].copy()
    half[bush] *= bs
    center[bush, 2] -= (1.0 - bs) * 0.6 * old  # bushes stay on the ground (centre 0.6 rz above it)
    valid[bush[gone]] = False


def _ferns(world, run, extra):
    rng = np.random.default_rng([world.seed, 7919, run, _STREAM["seasons"], 1])
    route = world.route
    lo, hi = route.min(0) - FERN_WIDTH, route.max(0) + FERN_WIDTH
    m = rng.poisson(FERN_DENSITY * (0.5 + 0.5 * leafiness(run)) * np.prod(hi - lo))
    xy = rng.uniform(lo, hi, (m, 2))
    rxy = rng.uniform(*FERN_RADIUS, (m, 2))
    h = rng.uniform(*FERN_HEIGHT, m)
    yaw = rng.uniform(0, np.pi, m)
    d, _ = cKDTree(_route_points(route)[0]).query(xy)
    keep = (d <= FERN_WIDTH) & (d >= rxy.max(1) + 1.0)  # the track itself stays clear
    xy, rxy, h, yaw = xy[keep], rxy[keep], h[keep], yaw[keep]
    # An ellipsoid of height h standing on the ground (centre at 0.4 h, semi-axis 0.6 h: partly sunk).
    z = world.terrain.height(xy) + 0.4 * h
    extra.add(ELLIPSOID, np.concatenate([xy, z[:, None]], 1), np.concatenate([rxy, 0.6 * h[:, None]], 1), rot_z(yaw),
              "foliage", FERN)


def _vehicles(world, run, extra):
    rng = _rng(world, run, "vehicles")
    reverse = run % 2 == 1  # trajectory.make_runs: odd runs drive the route in reverse
    side = 1.0 if reverse else -1.0  # the run's own side (left of the route when reversed)
    if world.name == "urban":
        xy, tan = _arc_samples(world.route, rng, TRAFFIC_SPACING)
        n = len(xy)
        left = np.stack([-tan[:, 1], tan[:, 0]], 1)
        big = rng.random(n) < 0.15  # vans and lorries
        size = np.where(big[:, None], [3.0, 1.1, 1.3], [2.2, 0.9, 0.75])
        off = -side * rng.uniform(1.6, 2.6, n)  # the oncoming lane
        c = xy + left * off[:, None]
        yaw = np.arctan2(tan[:, 1], tan[:, 0]) + rng.normal(0, 0.03, n)
        extra.add(BOX, np.concatenate([c, (size[:, 2] + 0.03)[:, None]], 1), size, rot_z(yaw), "metal", TRAFFIC)
    xy, tan = _arc_samples(world.route, rng, PEDESTRIAN_SPACING[world.name])
    n = len(xy)
    left = np.stack([-tan[:, 1], tan[:, 0]], 1)
    if world.name == "urban":  # on a sidewalk, either side (roads are 11-16 m wide, sidewalks 3 m)
        off = rng.choice([-1.0, 1.0], n) * rng.uniform(8.0, 8.5, n)
        ground = 0.15
    else:  # on the path, beside the platform's line
        off = -side * rng.uniform(1.8, 2.8, n)
        ground = 0.0
    height = rng.uniform(1.55, 1.9, n)
    r = rng.uniform(0.2, 0.28, n)
    c = xy + left * off[:, None]
    extra.add(CYLINDER, np.concatenate([c, (ground + height / 2)[:, None]], 1), np.stack([r, r, height / 2], 1),
              np.broadcast_to(np.eye(3), (n, 3, 3)), "cloth", PEDESTRIAN)


def _branches(world, run, extra):
    rng = _rng(world, run, "ground")
    rng.normal(size=3 * GROUND_TERMS)  # the terrain terms' draws (terrain_for_run) come first
    route = world.route
    lo, hi = route.min(0) - BRANCH_WIDTH, route.max(0) + BRANCH_WIDTH
    m = rng.poisson(BRANCH_DENSITY * np.prod(hi - lo))
    xy = rng.uniform(lo, hi, (m, 2))
    r = rng.uniform(0.03, 0.08, m)
    hl = rng.uniform(0.5, 2.0, m)
    yaw = rng.uniform(0, np.pi, m)
    d, _ = cKDTree(_route_points(route)[0]).query(xy)
    keep = (d <= BRANCH_WIDTH) & (d >= hl + 1.5)  # not on the track itself
    xy, r, hl, yaw = xy[keep], r[keep], hl[keep], yaw[keep]
    z = world.terrain.height(xy) + 0.7 * r
    extra.add(CYLINDER, np.concatenate([xy, z[:, None]], 1), np.stack([r, r, hl], 1),
              rot_z(yaw) @ rot_y(np.full(len(xy), np.pi / 2)), "wood", CLUTTER)


def terrain_for_run(world, run: int) -> Terrain:
    """The ground of run `run`: the world's terrain plus, with the "ground" group on the forest,
    `GROUND_TERMS` small short-wavelength terms of its own (the floor's litter and relief)."""
    t = world.terrain
    if not (world.changes.has("ground") and world.name == "forest"):
        return t
    u = _rng(world, run, "ground").normal(size=3 * GROUND_TERMS).reshape(3, GROUND_TERMS)
    lo, hi = GROUND_WAVELENGTH
    lam = lo + (hi - lo) * (0.5 + 0.5 * np.tanh(u[0]))
    ang = np.pi * (1.0 + np.tanh(u[1]))
    wave = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / lam)[:, None]
    phase = np.mod(3.0 * u[2], 2 * np.pi)
    return Terrain(t.base, np.concatenate([t.amp, np.full(GROUND_TERMS, GROUND_AMP)]),
                   np.concatenate([t.wave, wave]), np.concatenate([t.phase, phase]), t.material)


class SensorEffects(NamedTuple):
    """A run's sensor: extrinsic offsets (already in its poses) and return quality.

    mount_offset: metres added to the sensor's mounting height; tilt_deg: (roll, pitch) degrees
    of the sensor against the platform; range_noise_scale: x the sensor's range noise;
    extra_dropout: share of the remaining returns also lost.
    """

    mount_offset: float = 0.0
    tilt_deg: tuple[float, float] = (0.0, 0.0)
    range_noise_scale: float = 1.0
    extra_dropout: float = 0.0

    @property
    def changes_returns(self) -> bool:
        return self.range_noise_scale != 1.0 or self.extra_dropout != 0.0


def sensor_effects(changes: RevisitChanges, seed: int, run: int) -> SensorEffects:
    """The run's `SensorEffects` (all neutral unless the "sensor" group is on)."""
    if not changes.has("sensor"):
        return SensorEffects()
    rng = np.random.default_rng([seed, 31, run, _STREAM["sensor"]])
    dz = float(np.clip(rng.normal(0.0, MOUNT_HEIGHT_SD), -MOUNT_HEIGHT_MAX, MOUNT_HEIGHT_MAX))
    tilt = np.clip(rng.normal(0.0, MOUNT_TILT_SD_DEG, 2), -MOUNT_TILT_MAX_DEG, MOUNT_TILT_MAX_DEG)
    return SensorEffects(dz, (float(tilt[0]), float(tilt[1])), float(rng.uniform(*RANGE_NOISE_SCALE)),
                         float(rng.uniform(*EXTRA_DROPOUT)))


def tilt_rotation(tilt_deg) -> np.ndarray:
    """[3, 3] sensor-to-platform rotation of a (roll, pitch) tilt in degrees (roll about x first)."""
    roll, pitch = np.deg2rad(np.asarray(tilt_deg, np.float64))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return ry @ rx


def lateral_offset(changes: RevisitChanges, world_name: str, seed: int, run: int, side: float,
                   offset: np.ndarray, smooth) -> np.ndarray:
    """The run's offset [S] (metres left of the route centreline) with the "lateral" group on.

    offset: the version-1 offset; side: +1 when the run keeps left of the centreline, -1 right;
    smooth(rng, n, corr): the trajectory module's correlated noise.
    """
    if not changes.has("lateral"):
        return offset
    rng = np.random.default_rng([seed, 31, run, _STREAM["lateral"]])
    dev = rng.normal(0.0, LATERAL_RUN_SD) + LATERAL_ALONG_SD * smooth(rng, len(offset), LATERAL_CORR)
    lo, hi = LATERAL_LIMITS[world_name]
    return side * np.clip(side * offset + dev, lo, hi)
