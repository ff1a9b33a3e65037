"""Exact ray casting of a spinning LiDAR against analytic primitives and a heightfield, in JAX.

Cost follows what is near the sensor, not the size of the world, through two culling stages:

1. host: a uniform grid over the primitives' footprints gives the candidates within reach of
   the sensor; the `capacity` nearest (by distance to their bounding spheres) fill a fixed-size
   buffer, padded and masked, so the jitted caster compiles once per (sensor, capacity);
2. jit: the scan's azimuth range is split into sectors; each sector keeps the `per_sector`
   nearest buffer primitives whose bounding spheres overlap its wedge (`lax.top_k`), and its
   rays are tested against those only.

A sector with more overlapping primitives than `per_sector` (or a scan with more candidates than
`capacity`) leaves the farthest ones out (counted in `overflow`). The nearest primitive left out
bounds how far a ray's answer is certain; returns beyond that bound are dropped (counted in
`uncertain`) instead of letting rays pass through culled objects. So every return is exact, the
same as the un-culled cast (`ScanCaster.cast(..., brute=True)`, also the baseline of
`python -m benchmarks.data synthetic`); small buffers shorten the range instead.

Geometry runs in a sensor-centred, world-aligned frame (primitive centres minus the sensor
position, in float64 on the host) so float32 keeps millimetre precision kilometres from the
world origin. This module does not know how worlds are built; it reads `Primitives` and
`Terrain` from `primitives`.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from typing import Iterable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax.data.synthetic.primitives import KIND_QUADRIC, KIND_SLAB, REFLECTIVITY, Primitives, Terrain
from geoadapt_jax.data.synthetic.revisits import SensorEffects
from geoadapt_jax.data.synthetic.sensors import Sensor, get_sensor

_BIG = 1e9  # "no hit" distance; finite so NaN/Inf checks stay quiet.
HIT_TERRAIN = -1
HIT_NONE = -2


@dataclasses.dataclass(frozen=True)
class CastConfig:
    """Static sizes of the caster (part of the compiled shape).

    capacity: primitives kept per scan after host culling (nearest first).
    sectors: target number of azimuth sectors; the largest divisor of the sensor's
      azimuth_steps not above it is used.
    per_sector: primitives tested per sector (nearest overlapping first).
    march_steps: equal heightfield steps along a ray from the sensor to max range.
    bisect_iters: bisections of a heightfield crossing's bracket (then a linear interpolation).
    """

    capacity: int = 1024
    sectors: int = 64
    per_sector: int = 48
    march_steps: int = 40
    bisect_iters: int = 10


class Scene(NamedTuple):
    """One scan's primitive buffer, sensor-centred, as fed to the jitted caster (C = capacity).

    center: [C, 3] float32, primitive centre minus the sensor position, metres (world axes).
    rot: [C, 3, 3] float32, local-to-world rotation.
    inv_half: [C, 3] float32, 1 / half-extents.
    kind: [C] int32; material: [C] int32; radius: [C] float32 bounding radius, metres.
    prim_id: [C] int32 index into the world's primitives; valid: [C] bool (False = padding).
    reach: [] float32, metres: every primitive left out of the buffer is at least this far away
      (1e9 when none was left out); returns beyond it cannot be certified and are dropped.
    """

    center: jax.Array
    rot: jax.Array
    inv_half: jax.Array
    kind: jax.Array
    material: jax.Array
    radius: jax.Array
    prim_id: jax.Array
    valid: jax.Array
    reach: jax.Array


class LocalTerrain(NamedTuple):
    """Terrain relative to the sensor: z' = base + sum amp sin(wave . xy' + phase), xy' = xy - origin.

    amp: [K] float32; wave: [K, 2] float32; phase: [K] float32 (origin folded in, mod 2 pi);
    base: [] float32 (terrain base minus sensor height); material: [] int32.
    """

    amp: jax.Array
    wave: jax.Array
    phase: jax.Array
    base: jax.Array
    material: jax.Array


class ScanArrays(NamedTuple):
    """Raw caster output for R = beams * azimuth_steps rays, beam-major (ring r, column a at r*A + a).

    xyz: [R, 3] float32, sensor frame metres (noisy range along the ray).
    intensity: [R] float32 in [0, 1].
    valid: [R] bool, a return within range that was not dropped.
    hit: [R] int32, primitive index, HIT_TERRAIN or HIT_NONE.
    overflow: [S] int32, overlapping primitives each sector had to drop.
    uncertain: [] int32, rays without a return because a primitive left out of the buffers could
      have been in front of their first hit (so every kept return is exact).
    """

    xyz: jax.Array
    intensity: jax.Array
    valid: jax.Array
    hit: jax.Array
    overflow: jax.Array
    uncertain: jax.Array


@dataclasses.dataclass
class Scan:
    """A host-side scan (numpy), see `ScanArrays`; `points()` gives the valid [n, 4] cloud."""

    xyz: np.ndarray
    intensity: np.ndarray
    valid: np.ndarray
    hit: np.ndarray
    ring: np.ndarray
    overflow: int
    uncertain: int
    candidates: int

    def points(self) -> np.ndarray:
        """[n, 4] float32: x, y, z (sensor frame, metres), intensity of the valid returns."""
        return np.concatenate([self.xyz[self.valid], self.intensity[self.valid, None]], axis=1)


def sector_count(azimuth_steps: int, target: int) -> int:
    """Largest divisor of `azimuth_steps` that is at most `target` (so sectors split columns evenly)."""
    return max(d for d in range(1, max(1, min(target, azimuth_steps)) + 1) if azimuth_steps % d == 0)


def _local_frame(center, rot, inv_half):
    """Scaled-local sensor origin [..., 3] and world-direction -> scaled-local matrix [..., 3, 3]."""
    m = jnp.swapaxes(rot, -1, -2) * inv_half[..., :, None]
    o = -jnp.einsum("...ij,...j->...i", m, center)
    return o, m


def _intersect(d, o, m, q, slab, ok, t_min):
    """Entry distance of rays against one primitive per group.

    d: [G, R, 3] unit ray directions (sensor at the origin), G groups (sectors) of R rays;
    o: [G, 3] scaled-local sensor origin of the group's primitive; m: [G, 3, 3] direction map;
    q, slab: [G, 3] constraint flags of its kind; ok: [G] bool (False = empty slot).
    Returns t [G, R] (metres, _BIG = miss) and face [G, R] int32 (0 = quadric, 1 + axis = slab).
    """
    # Written per axis on [G, R] arrays so that XLA fuses everything into one cache-sized loop.
    dl = [m[:, None, i, 0] * d[..., 0] + m[:, None, i, 1] * d[..., 1] + m[:, None, i, 2] * d[..., 2]
          for i in range(3)]
    oo = [o[:, None, i] for i in range(3)]
    qq = [q[:, None, i] for i in range(3)]
    a = qq[0] * dl[0] * dl[0] + qq[1] * dl[1] * dl[1] + qq[2] * dl[2] * dl[2]
    b = qq[0] * oo[0] * dl[0] + qq[1] * oo[1] * dl[1] + qq[2] * oo[2] * dl[2]
    c = qq[0] * oo[0] * oo[0] + qq[1] * oo[1] * oo[1] + qq[2] * oo[2] * oo[2] - 1.0
    flat = a < 1e-12  # boxes, or a ray along a cylinder's axis: the quadric does not bound t
    disc = b * b - a * c
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    inv_a = 1.0 / jnp.where(flat, 1.0, a)
    inside_q = c <= 0.0
    entry = jnp.where(flat, jnp.where(inside_q, -_BIG, _BIG), (-b - sq) * inv_a)
    exit_ = jnp.where(flat, jnp.where(inside_q, _BIG, -_BIG), jnp.where(disc < 0, -_BIG, (-b + sq) * inv_a))
    face = jnp.zeros(entry.shape, jnp.int32)
    for i in range(3):
        small = jnp.abs(dl[i]) < 1e-12
        inv = 1.0 / jnp.where(small, 1.0, dl[i])
        ta, tb = (-1.0 - oo[i]) * inv, (1.0 - oo[i]) * inv
        inside = jnp.abs(oo[i]) <= 1.0
        lo = jnp.where(small, jnp.where(inside, -_BIG, _BIG), jnp.minimum(ta, tb))
        hi = jnp.where(small, jnp.where(inside, _BIG, -_BIG), jnp.maximum(ta, tb))
        active = slab[:, None, i] > 0
        lo = jnp.where(active, lo, -_BIG)
        hi = jnp.where(active, hi, _BIG)
        face = jnp.where(lo > entry, i + 1, face)
        entry = jnp.maximum(entry, lo)
        exit_ = jnp.minimum(exit_, hi)
    # Rays that start inside a solid (entry behind the sensor) do not see it: the sensor is never
    # placed inside geometry, and this keeps min-range clutter out.
    hit = ok[:, None] & (entry <= exit_) & (entry > t_min)
    return jnp.where(hit, entry, _BIG), face


def _uniform_hash(ray_id, prim_id, seed):
    """[G, R] float32 in [0, 1): a cheap integer hash of (ray, primitive, scan seed), uint32 in."""
    x = ray_id * jnp.uint32(0x9E3779B1) ^ prim_id[:, None] * jnp.uint32(0x85EBCA77) ^ seed
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    x = x ^ (x >> 16)
    return (x >> 8).astype(jnp.float32) * jnp.float32(2.0 ** -24)


def _nearest_hits(d, center, rot, inv_half, kind, ok, t_min, gaps=None):
    """Nearest hit of each ray among its group's k primitives, one primitive per loop step.

    d: [G, R, 3]; center: [G, k, 3]; rot: [G, k, 3, 3]; inv_half: [G, k, 3]; kind: [G, k];
    ok: [G, k] bool. Returns t [G, R] (_BIG = miss), slot [G, R] int32 in [0, k), face [G, R].
    gaps: None (every primitive solid) or (porosity [G, k] float32, ray_id [G, R] uint32,
    prim_id [G, k] uint32, seed [] uint32): a ray passes through a primitive, as through a gap in
    foliage, with that primitive's porosity (a hash of ray, primitive and scan, so the same ray
    of the same scan always finds the same gaps).
    A loop over k keeps each step's [G, R] working set in cache; broadcasting [G, R, k] at once
    measured about 9x slower on CPU.
    """
    o, m = _local_frame(center, rot, inv_half)
    q = jnp.asarray(KIND_QUADRIC)[kind]
    slab = jnp.asarray(KIND_SLAB)[kind]
    k = kind.shape[1]
    if gaps is not None:
        porosity, ray_id, prim_id, seed = gaps

    def step(carry, xs):
        t_best, slot_best, face_best = carry
        if gaps is None:
            j, oj, mj, qj, sj, okj = xs
        else:
            j, oj, mj, qj, sj, okj, pj, idj = xs
        t, face = _intersect(d, oj, mj, qj, sj, okj, t_min)
        if gaps is not None:
            t = jnp.where(_uniform_hash(ray_id, idj, seed) < pj[:, None], _BIG, t)
        better = t < t_best
        return (jnp.where(better, t, t_best), jnp.where(better, j, slot_best),
                jnp.where(better, face, face_best)), None

    shape = d.shape[:2]
    init = (jnp.full(shape, _BIG, jnp.float32), jnp.zeros(shape, jnp.int32), jnp.zeros(shape, jnp.int32))
    per_slot = (o, m, q, slab, ok) if gaps is None else (o, m, q, slab, ok, porosity, prim_id)
    xs = (jnp.arange(k, dtype=jnp.int32),) + tuple(jnp.swapaxes(x, 0, 1) for x in per_slot)
    (t, slot, face), _ = jax.lax.scan(step, init, xs)
    return t, slot, face


def _terrain_hit(d, ter: LocalTerrain, t_max: float, steps: int, iters: int):
    """First crossing of rays d [R, 3] with the terrain: t [R] (_BIG = none), normal [R, 3]."""
    if ter.amp.shape[0] == 0:  # flat plane z' = base: closed form
        down = d[:, 2] < -1e-9
        t = jnp.where(down, ter.base / jnp.where(down, d[:, 2], -1.0), _BIG)
        t = jnp.where(t > 0, t, _BIG)
        normal = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], d.dtype), d.shape)
        return t, normal

    def f(t):  # signed height of the ray point above the ground, t: [R]
        arg = (ter.wave @ d[:, :2].T).T * t[:, None] + ter.phase
        return t * d[:, 2] - (ter.base + jnp.sum(ter.amp * jnp.sin(arg), -1))

    # March in equal steps, advancing each sinusoid by the angle-addition rotation instead of
    # calling sin at every sample (sin dominated the cost); then refine the first bracket exactly.
    dt = t_max / steps
    alpha = d[:, :2] @ ter.wave.T  # [R, K] phase rate along the ray, rad/m
    rot_c, rot_s = jnp.cos(alpha * dt), jnp.sin(alpha * dt)
    r = d.shape[0]

    def march(carry, j):
        sn, cs, f_prev, found, lo, hi = carry
        sn, cs = sn * rot_c + cs * rot_s, cs * rot_c - sn * rot_s
        t = (j + 1) * dt
        f_now = t * d[:, 2] - (ter.base + sn @ ter.amp)
        cross = (~found) & (f_now <= 0.0) & (f_prev > 0.0)
        lo = jnp.where(cross, t - dt, lo)
        hi = jnp.where(cross, t, hi)
        return (sn, cs, f_now, found | cross, lo, hi), None

    init = (jnp.broadcast_to(jnp.sin(ter.phase), (r, alpha.shape[1])),
            jnp.broadcast_to(jnp.cos(ter.phase), (r, alpha.shape[1])),
            -ter.base - jnp.sum(ter.amp * jnp.sin(ter.phase)) + jnp.zeros(r, d.dtype),
            jnp.zeros(r, bool), jnp.zeros(r, d.dtype), jnp.full(r, dt, d.dtype))
    (_, _, _, found, lo, hi), _ = jax.lax.scan(march, init, jnp.arange(steps, dtype=d.dtype))

    def bisect(_, c):
        lo, hi = c
        mid = 0.5 * (lo + hi)
        above = f(mid) > 0.0
        return jnp.where(above, mid, lo), jnp.where(above, hi, mid)

    lo, hi = jax.lax.fori_loop(0, iters, bisect, (lo, hi))
    # The bracket is now well under a millimetre wide: interpolate the crossing linearly in it.
    f_lo, f_hi = f(lo), f(hi)
    denom = f_lo - f_hi
    frac = jnp.where(denom > 1e-12, f_lo / jnp.where(denom > 1e-12, denom, 1.0), 1.0)
    t = jnp.where(found, lo + jnp.clip(frac, 0.0, 1.0) * (hi - lo), _BIG)
    xy = t[:, None] * d[:, :2]
    arg = xy @ ter.wave.T + ter.phase
    grad = (jnp.cos(arg) * ter.amp) @ ter.wave
    normal = jnp.concatenate([-grad, jnp.ones_like(grad[:, :1])], -1)
    return t, normal


def _finish(d_w, d_s, scene: Scene, slot, t_prim, face, cut, ter: LocalTerrain, key, sensor: Sensor,
            config: CastConfig):
    """Turns the nearest primitive hit per ray into points: terrain, normals, intensity, noise.

    cut: [R] float32, metres up to which the ray's answer is certain (see `Scene.reach`).
    """
    c, rot, ih = scene.center[slot], scene.rot[slot], scene.inv_half[slot]
    o, m = _local_frame(c, rot, ih)
    dl = jnp.einsum("rij,rj->ri", m, d_w)
    u = o + t_prim[:, None] * dl
    q = jnp.asarray(KIND_QUADRIC)[scene.kind[slot]]
    n_quad = q * u
    n_slab = (face[:, None] - 1 == jnp.arange(3)) * jnp.sign(u)
    n_local = jnp.where(face[:, None] == 0, n_quad, n_slab) * ih
    n_prim = jnp.einsum("rij,rj->ri", rot, n_local)

    t_ter, n_ter = _terrain_hit(d_w, ter, sensor.max_range, config.march_steps,
                                config.bisect_iters)
    use_ter = t_ter < t_prim
    t = jnp.minimum(t_ter, t_prim)
    normal = jnp.where(use_ter[:, None], n_ter, n_prim)
    material = jnp.where(use_ter, ter.material, scene.material[slot])
    cos = jnp.abs(jnp.sum(normal * d_w, -1)) / jnp.maximum(jnp.linalg.norm(normal, axis=-1), 1e-12)
    hit_any = t < _BIG
    hit = jnp.where(use_ter, HIT_TERRAIN, scene.prim_id[slot])
    hit = jnp.where(hit_any, hit, HIT_NONE).astype(jnp.int32)

    k_range, k_drop, k_int = jax.random.split(key, 3)
    rng = t + sensor.range_noise * jax.random.normal(k_range, t.shape, t.dtype)
    rho = jnp.asarray(REFLECTIVITY)[material]
    intensity = rho * (0.25 + 0.75 * cos) * (1.0 + 0.05 * jax.random.normal(k_int, t.shape, t.dtype))
    intensity = jnp.clip(intensity, 0.0, 1.0)
    valid = hit_any & (t <= sensor.max_range) & (rng >= sensor.min_range)
    cut = jnp.minimum(cut, scene.reach)
    certain = t <= cut
    # Rays whose answer (a return or a miss) is not certified within the sensor's range.
    uncertain = jnp.sum((t > cut) & (cut < sensor.max_range)).astype(jnp.int32)
    valid = valid & certain & (jax.random.uniform(k_drop, t.shape) >= sensor.dropout)
    xyz = jnp.where(valid[:, None], d_s * rng[:, None], 0.0)
    hit = jnp.where(valid, hit, HIT_NONE)
    return xyz, jnp.where(valid, intensity, 0.0), valid, hit, uncertain


def _gap_seed(key):
    """The scan's seed of foliage gaps (its own stream: the noise keys split from `key` stay as they are)."""
    return jax.random.bits(jax.random.fold_in(key, 0x6A9), (), jnp.uint32)


def _cast_culled(scene: Scene, rot_ws, ter: LocalTerrain, key, sensor: Sensor, config: CastConfig,
                 porosity=None) -> ScanArrays:
    e, a = sensor.beams, sensor.azimuth_steps
    s = sector_count(a, config.sectors)
    k = min(config.per_sector, scene.valid.shape[0])
    d_s = jnp.asarray(sensor.directions(), jnp.float32)  # [E, A, 3]
    d_w = d_s @ rot_ws.T
    # Sector s holds columns [s A/S, (s+1) A/S) of every beam.
    d_sec = d_w.reshape(e, s, a // s, 3).transpose(1, 0, 2, 3).reshape(s, e * (a // s), 3)

    # Bounding sphere of each primitive seen from the sensor, projected on the sensor's xy-plane:
    # a ray can only hit the primitive if its azimuth falls inside that disc's angular span.
    p_s = scene.center @ rot_ws
    az = jnp.arctan2(p_s[:, 1], p_s[:, 0])
    dxy = jnp.sqrt(p_s[:, 0] ** 2 + p_s[:, 1] ** 2)  # not jnp.hypot: its guards trip debug_infs eagerly
    half_span = jnp.where(dxy > scene.radius,
                          jnp.arcsin(jnp.clip(scene.radius / jnp.maximum(dxy, 1e-6), 0.0, 1.0)), jnp.pi)
    centres = -jnp.pi + (jnp.arange(s) + 0.5) * (2.0 * jnp.pi / s)
    diff = jnp.abs(jnp.mod(az[None, :] - centres[:, None] + jnp.pi, 2.0 * jnp.pi) - jnp.pi)
    overlap = (diff <= half_span[None, :] + jnp.pi / s + 1e-4) & scene.valid[None, :]
    dist = jnp.linalg.norm(scene.center, axis=-1) - scene.radius
    score = jnp.where(overlap, -dist, jnp.finfo(jnp.float32).min)
    fmin = jnp.finfo(jnp.float32).min
    if scene.valid.shape[0] > k:
        # One extra: the nearest primitive a sector leaves out bounds how far its rays are certain.
        vals, idx = jax.lax.top_k(score, k + 1)
        cut = jnp.where(vals[:, k] > fmin, -vals[:, k], _BIG)
        vals, idx = vals[:, :k], idx[:, :k]
    else:
        vals, idx = jax.lax.top_k(score, k)
        cut = jnp.full((s,), _BIG, jnp.float32)
    ok = vals > fmin
    overflow = jnp.maximum(jnp.sum(overlap, -1) - k, 0).astype(jnp.int32)

    gaps = None
    if porosity is not None:
        ray_id = jnp.arange(e * a, dtype=jnp.uint32).reshape(e, s, a // s).transpose(1, 0, 2).reshape(s, -1)
        gaps = (porosity[idx], ray_id, scene.prim_id[idx].astype(jnp.uint32), _gap_seed(key))
    t_prim, best, face = _nearest_hits(d_sec, scene.center[idx], scene.rot[idx], scene.inv_half[idx],
                                       scene.kind[idx], ok, sensor.min_range, gaps)
    slot = jnp.take_along_axis(idx, best, -1)  # [S, Rs] buffer index

    def to_beam_major(x):
        return x.reshape((s, e, a // s) + x.shape[2:]).swapaxes(0, 1).reshape((e * a,) + x.shape[2:])

    cut = to_beam_major(jnp.broadcast_to(cut[:, None], slot.shape))
    xyz, intensity, valid, hit, uncertain = _finish(
        d_w.reshape(-1, 3), d_s.reshape(-1, 3), scene, to_beam_major(slot), to_beam_major(t_prim),
        to_beam_major(face), cut, ter, key, sensor, config)
    return ScanArrays(xyz, intensity, valid, hit, overflow, uncertain)


def _cast_all(scene: Scene, rot_ws, ter: LocalTerrain, key, sensor: Sensor, config: CastConfig,
              porosity=None) -> ScanArrays:
    """Every ray against every buffer primitive, no culling (the baseline and the test oracle)."""
    d_s = jnp.asarray(sensor.directions(), jnp.float32).reshape(-1, 3)
    d_w = d_s @ rot_ws.T
    gaps = None
    if porosity is not None:
        gaps = (porosity[None], jnp.arange(d_s.shape[0], dtype=jnp.uint32)[None],
                scene.prim_id[None].astype(jnp.uint32), _gap_seed(key))
    t_prim, slot, face = _nearest_hits(d_w[None], scene.center[None], scene.rot[None], scene.inv_half[None],
                                       scene.kind[None], scene.valid[None], sensor.min_range, gaps)
    cut = jnp.full(t_prim.shape[1:], _BIG, jnp.float32)
    xyz, intensity, valid, hit, uncertain = _finish(d_w, d_s, scene, slot[0], t_prim[0], face[0], cut, ter, key,
                                                    sensor, config)
    return ScanArrays(xyz, intensity, valid, hit, jnp.zeros(1, jnp.int32), uncertain)


cast_scene = jax.jit(_cast_culled, static_argnames=("sensor", "config"))
cast_scene.__doc__ = """Jitted culled cast of one sensor-centred `Scene` (see `ScanCaster`).

Args: scene (capacity C), rot_ws [3, 3] float32 sensor-to-world rotation, terrain `LocalTerrain`,
key (consumed: range noise, dropout, intensity noise, foliage gaps), sensor and config static,
porosity: None (solid primitives) or [C] float32, the chance a ray passes through each.
Returns `ScanArrays`.
"""
cast_scene_all = jax.jit(_cast_all, static_argnames=("sensor", "config"))


class CullGrid:
    """Host-side uniform grid over primitive centres (xy) for the first culling stage."""

    def __init__(self, center: np.ndarray, radius: np.ndarray, cell: float = 16.0):
        self.cell = float(cell)
        self.center, self.radius = center, radius
        self.max_radius = float(radius.max()) if len(radius) else 0.0
        if len(radius) == 0:
            self.lo, self.shape = np.zeros(2), (1, 1)
            self.order, self.start = np.zeros(0, np.int64), np.zeros(2, np.int64)
            return
        self.lo = center[:, :2].min(0)
        ij = np.floor((center[:, :2] - self.lo) / self.cell).astype(np.int64)
        self.shape = tuple(int(v) for v in ij.max(0) + 1)
        flat = ij[:, 0] * self.shape[1] + ij[:, 1]
        self.order = np.argsort(flat, kind="stable")
        self.start = np.searchsorted(flat[self.order], np.arange(self.shape[0] * self.shape[1] + 1))

    def query(self, xy: np.ndarray, reach: float) -> np.ndarray:
        """Indices of primitives whose centre cell lies within `reach` (+ the largest radius) of xy."""
        r = reach + self.max_radius
        i0, j0 = np.floor((np.asarray(xy) - r - self.lo) / self.cell).astype(int)
        i1, j1 = np.floor((np.asarray(xy) + r - self.lo) / self.cell).astype(int)
        i0, j0 = max(i0, 0), max(j0, 0)
        i1, j1 = min(i1, self.shape[0] - 1), min(j1, self.shape[1] - 1)
        if i1 < i0 or j1 < j0:
            return np.zeros(0, np.int64)
        rows = np.arange(i0, i1 + 1) * self.shape[1]
        lo = self.start[rows + j0]
        hi = self.start[rows + j1 + 1]
        return np.concatenate([self.order[a:b] for a, b in zip(lo, hi)])


class ScanCaster:
    """Casts scans of one sensor in one (per-run) scene: host culling + the jitted caster.

    prims: the primitives of the run; valid: [P] bool, primitives present in this run;
    terrain: the run's `Terrain`; effects: the run's extra range noise and dropout
    (`revisits.SensorEffects`; None or neutral: the sensor's own only); porosity: None (every
    primitive solid) or [P] float, the chance that a ray passes through each (foliage gaps).
    """

    def __init__(self, prims: Primitives, valid: np.ndarray, terrain: Terrain, sensor: Sensor | str,
                 config: CastConfig = CastConfig(), effects: SensorEffects | None = None,
                 porosity: np.ndarray | None = None):
        self.sensor = get_sensor(sensor)
        self.config = config
        self.effects = effects if effects is not None and effects.changes_returns else None
        keep = np.flatnonzero(valid)
        self.ids = keep.astype(np.int32)
        self.prims = prims.take(keep)
        self.porosity = None
        if porosity is not None and np.any(np.asarray(porosity)[keep] > 0):
            self.porosity = np.asarray(porosity, np.float32)[keep]
        self.radius = self.prims.bounding_radius()
        self.grid = CullGrid(self.prims.center, self.radius)
        self.terrain = terrain
        self._inv_half = (1.0 / self.prims.half).astype(np.float32)
        self._rot = self.prims.rot.astype(np.float32)

    def scene(self, origin: np.ndarray, capacity: int | None = None) -> tuple[Scene, int]:
        """The `capacity` nearest primitives within range of `origin` [3] (world metres), padded.

        Returns (scene, number of candidates within range before truncation).
        """
        cap = self.config.capacity if capacity is None else capacity
        cand = self.grid.query(origin[:2], self.sensor.max_range)
        dist = np.linalg.norm(self.prims.center[cand] - origin, axis=1) - self.radius[cand]
        near = dist < self.sensor.max_range
        cand, dist = cand[near], dist[near]
        n_in_range = len(cand)
        reach = _BIG
        if len(cand) > cap:
            order = np.argpartition(dist, cap)
            reach = float(dist[order[cap]])  # nearest primitive left out
            cand = cand[order[:cap]]
        cand = np.sort(cand)  # order-independent of argpartition's internals
        n = len(cand)
        pad = cap - n

        def padded(x, fill):
            return np.concatenate([x, np.full((pad,) + x.shape[1:], fill, x.dtype)])

        p = self.prims
        eye = np.broadcast_to(np.eye(3, dtype=np.float32), (pad, 3, 3))
        scene = Scene(
            center=padded((p.center[cand] - origin).astype(np.float32), 0.0),
            rot=np.concatenate([self._rot[cand], eye]),
            inv_half=padded(self._inv_half[cand], 1.0),
            kind=padded(p.kind[cand], 0),
            material=padded(p.material[cand], 0),
            radius=padded(self.radius[cand].astype(np.float32), 0.0),
            prim_id=padded(self.ids[cand], -1),
            valid=padded(np.ones(n, bool), False),
            reach=np.float32(reach),
        )
        self._last = (cand, pad)
        return scene, n_in_range

    def _porosity(self) -> np.ndarray | None:
        """[C] float32 porosity of the buffer the last `scene` call filled (None when all solid)."""
        if self.porosity is None:
            return None
        cand, pad = self._last
        return np.concatenate([self.porosity[cand], np.zeros(pad, np.float32)])

    def local_terrain(self, origin: np.ndarray) -> LocalTerrain:
        t = self.terrain
        phase = np.mod(t.wave @ origin[:2] + t.phase, 2.0 * np.pi)
        return LocalTerrain(t.amp.astype(np.float32), t.wave.astype(np.float32), phase.astype(np.float32),
                            np.float32(t.base - origin[2]), np.int32(t.material))

    def dispatch(self, pose: np.ndarray, key, *, brute: bool = False):
        """Starts the cast of the scan at `pose` [4, 4] (T_world_sensor); returns a handle for `fetch`."""
        pose = np.asarray(pose, np.float64)
        origin = pose[:3, 3]
        scene, n = self.scene(origin, capacity=max(len(self.ids), 1) if brute else None)
        # Porous scenes pass their porosity; solid ones call the caster exactly as version 1 did.
        porosity = self._porosity()
        porous = {} if porosity is None else {"porosity": porosity}
        fn = cast_scene_all if brute else cast_scene  # brute: every primitive of the run, no culling
        out = fn(scene, pose[:3, :3].astype(np.float32), self.local_terrain(origin), key, sensor=self.sensor,
                 config=self.config, **porous)
        return out, n, key

    def fetch(self, handle) -> Scan:
        out, n, key = handle
        out = jax.device_get(out)
        ring = np.repeat(np.arange(self.sensor.beams, dtype=np.int32), self.sensor.azimuth_steps)
        xyz, intensity, valid, hit = out.xyz, out.intensity, out.valid, out.hit
        if self.effects is not None:
            xyz, intensity, valid, hit = self._degrade(key, xyz, intensity, valid, hit)
        return Scan(xyz, intensity, valid, hit, ring, int(out.overflow.sum()), int(out.uncertain), n)

    def _degrade(self, key, xyz, intensity, valid, hit):
        """The run's extra range noise (along each ray) and dropout, drawn from the scan's key.

        Host-side so the jitted caster (and generator version 1's bytes) stay as they are; the
        extra noise has variance (scale^2 - 1) x the sensor's, so the total is scale x its sd.
        """
        e = self.effects
        rng = np.random.default_rng(np.asarray(jax.random.key_data(key), np.uint32).ravel().tolist() + [97])
        r = np.linalg.norm(xyz, axis=1)
        extra = self.sensor.range_noise * np.sqrt(max(e.range_noise_scale ** 2 - 1.0, 0.0))
        r_new = r + extra * rng.standard_normal(len(r))
        keep = valid & (r_new >= self.sensor.min_range) & (r_new <= self.sensor.max_range)
        keep &= rng.random(len(r)) >= e.extra_dropout
        scale = np.where(keep, r_new / np.where(r > 0, r, 1.0), 0.0).astype(np.float32)
        return (xyz * scale[:, None], np.where(keep, intensity, 0.0).astype(intensity.dtype), keep,
                np.where(keep, hit, HIT_NONE).astype(hit.dtype))

    def cast(self, pose: np.ndarray, key, *, brute: bool = False) -> Scan:
        return self.fetch(self.dispatch(pose, key, brute=brute))

    def cast_many(self, poses: Iterable[np.ndarray], keys: Iterable) -> Iterator[Scan]:
        """Casts scans in order, preparing the next scan on the host while the current one runs."""
        pending = deque()
        for pose, k in zip(poses, keys):
            pending.append(self.dispatch(pose, k))
            if len(pending) > 1:
                yield self.fetch(pending.popleft())
        while pending:
            yield self.fetch(pending.popleft())


def cast_scan(world, pose: np.ndarray, sensor: Sensor | str, *, key=None, run: int = 0,
              config: CastConfig = CastConfig(), brute: bool = False) -> Scan:
    """Casts one scan of `sensor` at `pose` ([4, 4] float64 T_world_sensor) in run `run` of `world`.

    The run's scene, foliage gaps and ground are the world's (`World.primitives_for_run`,
    `porosity_for_run`, `terrain_for_run`);
    a run's extra range noise and dropout (`Run.sensor`) are the generator's, not applied here.

    `key` (consumed for noise and dropout) defaults to ``jax.random.key(0)``. For many scans build
    one `ScanCaster` (``world.caster(sensor, run)``) instead: this rebuilds the culling grid.
    """
    prims, valid = world.primitives_for_run(run)
    caster = ScanCaster(prims, valid, world.terrain_for_run(run), sensor, config,
                        porosity=world.porosity_for_run(run))
    return caster.cast(pose, jax.random.key(0) if key is None else key, brute=brute)
