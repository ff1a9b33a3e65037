"""Procedural worlds: urban (the source domain), forest (the target domain) and campus.

A world is a list of analytic primitives, a terrain and a route (a polyline the runs follow),
all drawn from one seed. Only the corridor the sensor can see from the route is populated, so
a several-km route stays cheap. Places differ from each other (block sizes, building heights,
street furniture, tree density and species vary with position) so that place recognition is
learnable; the two main worlds differ strongly in what they contain (boxes on flat ground vs
trunks, canopies and bushes on rolling terrain). `World.primitives_for_run` and
`World.terrain_for_run` apply the changes between runs: version 1's small jitter (parked cars
come and go, bushes and canopies grow or shrink), then the groups of `World.changes`
(`revisits`: trees, seasons, vehicles, ground; the sensor and lateral groups act on the runs).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from geoadapt_jax.data.synthetic import revisits
from geoadapt_jax.data.synthetic.primitives import (
    BOX, BUSH, CANOPY, CAR, CYLINDER, ELLIPSOID, MATERIAL_IDS, PrimitiveBuilder, Primitives, Terrain,
    rot_y, rot_z,
)
from geoadapt_jax.data.synthetic.revisits import RevisitChanges, get_revisit_changes

WORLDS = ("urban", "forest", "campus")
DEFAULT_ROUTE_LENGTH = 3000.0  # metres
_CORRIDOR = 130.0  # metres either side of the route that get populated (beyond the demo ranges)


@dataclasses.dataclass
class World:
    """A generated world.

    name: "urban", "forest" or "campus"; seed: the generating seed.
    primitives: the base scene (run-independent order; hit ids index it).
    terrain: the ground; route: [M, 2] float64 polyline, world metres.
    lane_offset: metres right of the route centreline that runs keep to (mirrored in reverse).
    spacing: mean metres between scans; speed: platform speed, m/s.
    changes: the groups of changes between runs (`revisits.RevisitChanges`; "v1": none).
    """

    name: str
    seed: int
    primitives: Primitives
    terrain: Terrain
    route: np.ndarray
    lane_offset: float
    spacing: float
    speed: float
    changes: RevisitChanges = revisits.PRESETS["realistic"]

    @property
    def route_length(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.route, axis=0), axis=1)))

    def primitives_for_run(self, run: int) -> tuple[Primitives, np.ndarray]:
        """The scene of run `run`: (primitives [P'], [P'] bool present in this run).

        The first P are the base scene's, in its order, with the run's changes; the run's
        additions (`revisits.scene_for_run`) follow, so P' = P under "v1".
        """
        rng = np.random.default_rng([self.seed, 7919, run])
        p = self.primitives
        center, half = p.center.copy(), p.half.copy()
        valid = np.ones(p.count, bool)
        car, bush, canopy = (np.flatnonzero(p.change == c) for c in (CAR, BUSH, CANOPY))
        # Draw every array whatever its size so the streams do not depend on each other.
        car_here = rng.random(len(car)) < 0.7
        car_shift = rng.normal(0.0, 0.7, len(car))
        bush_here = rng.random(len(bush)) < 0.92
        bush_scale = rng.uniform(0.8, 1.15, len(bush))
        canopy_scale = rng.uniform(0.9, 1.06, len(canopy))
        valid[car] = car_here
        center[car] += p.rot[car][:, :, 0] * car_shift[:, None]  # along the car's length
        valid[bush] = bush_here
        half[bush] *= bush_scale[:, None]
        center[bush, 2] -= (1.0 - bush_scale) * p.half[bush, 2]  # keep the bush on the ground
        half[canopy] *= canopy_scale[:, None]
        return revisits.scene_for_run(self, run, p._replace(center=center, half=half), valid)

    def porosity_for_run(self, run: int) -> np.ndarray | None:
        """[P'] float, the chance a ray passes through each of the run's primitives (foliage
        gaps, the "seasons" group), or None when every primitive is solid."""
        return revisits.porosity_for_run(self, run, self.primitives_for_run(run)[0])

    def terrain_for_run(self, run: int) -> Terrain:
        """The ground of run `run` (the world's terrain unless the "ground" group changes it)."""
        return revisits.terrain_for_run(self, run)

    def height(self, xy: np.ndarray) -> np.ndarray:
        return self.terrain.height(xy)


def make_world(name: str, seed: int = 0, *, route_length: float = DEFAULT_ROUTE_LENGTH,
               revisit_changes: str | RevisitChanges | None = None) -> World:
    """Generates world `name` ("urban", "forest", "campus") from `seed` with a route of `route_length` m.

    revisit_changes: what differs between its runs (`revisits.get_revisit_changes`: "realistic",
    the default, "v1" for generator version 1's worlds, or groups such as "trees+sensor"). The
    base scene does not depend on it.
    """
    changes = get_revisit_changes(revisit_changes)
    if name not in WORLDS:
        raise ValueError(f"unknown world {name!r}; expected one of {WORLDS}")
    if route_length < 50.0:
        raise ValueError(f"route_length must be at least 50 m, got {route_length}")
    world = {"urban": _urban, "forest": _forest, "campus": _campus}[name](int(seed), float(route_length))
    return dataclasses.replace(world, changes=changes)


# ----------------------------------------------------------------------------------------------
# Shared helpers


def _flat(material: str) -> Terrain:
    return Terrain(0.0, np.zeros(0), np.zeros((0, 2)), np.zeros(0), MATERIAL_IDS[material])


def _field(rng, n: int, wavelengths: tuple[float, float]):
    """A smooth random field in about [-1, 1]: f(xy [m, 2]) -> [m]."""
    lam = rng.uniform(*wavelengths, n)
    ang = rng.uniform(0, 2 * np.pi, n)
    wave = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / lam)[:, None]
    phase = rng.uniform(0, 2 * np.pi, n)
    return lambda xy: np.sin(np.asarray(xy) @ wave.T + phase).sum(-1) / np.sqrt(n / 2.0)


def _grid_lines(rng, n: int, spacing: tuple[float, float]) -> np.ndarray:
    gaps = rng.uniform(*spacing, n - 1)
    x = np.concatenate([[0.0], np.cumsum(gaps)])
    return x - x.mean()


def _grid_walk(rng, xs: np.ndarray, ys: np.ndarray, length: float, margin: int = 1) -> np.ndarray:
    """A route along grid roads: straight on or turns at intersections, preferring unused roads."""
    lo_i, hi_i, lo_j, hi_j = margin, len(xs) - 1 - margin, margin, len(ys) - 1 - margin
    i, j = (lo_i + hi_i) // 2, (lo_j + hi_j) // 2
    heading = int(rng.integers(4))
    moves = [(1, 0), (0, 1), (-1, 0), (0, -1)]
    used, pts, total = set(), [(i, j)], 0.0
    while total < length:
        options, weights = [], []
        for turn, w in ((0, 2.0), (1, 1.0), (3, 1.0)):
            h = (heading + turn) % 4
            ni, nj = i + moves[h][0], j + moves[h][1]
            if lo_i <= ni <= hi_i and lo_j <= nj <= hi_j:
                edge = frozenset([(i, j), (ni, nj)])
                options.append((h, ni, nj, edge))
                weights.append(w * (0.15 if edge in used else 1.0))
        if not options:  # dead end at a corner of the grid: turn round
            h = (heading + 2) % 4
            options, weights = [(h, i + moves[h][0], j + moves[h][1], None)], [1.0]
        w = np.asarray(weights) / np.sum(weights)
        heading, ni, nj, edge = options[rng.choice(len(options), p=w)]
        used.add(edge)
        total += abs(xs[ni] - xs[i]) + abs(ys[nj] - ys[j])
        i, j = ni, nj
        pts.append((i, j))
    poly = np.array([[xs[a], ys[b]] for a, b in pts])
    return _fillet(poly, 8.0)


def _fillet(poly: np.ndarray, radius: float) -> np.ndarray:
    """Rounds the polyline's corners with short quadratic arcs (at most `radius` from the corner)."""
    out = [poly[0]]
    for k in range(1, len(poly) - 1):
        a, v, b = poly[k - 1], poly[k], poly[k + 1]
        u1, u2 = v - a, b - v
        l1, l2 = np.linalg.norm(u1), np.linalg.norm(u2)
        u1, u2 = u1 / l1, u2 / l2
        if abs(u1[0] * u2[1] - u1[1] * u2[0]) < 1e-6 and np.dot(u1, u2) > 0:
            continue
        r = min(radius, 0.45 * l1, 0.45 * l2)
        p0, p2 = v - r * u1, v + r * u2
        for s in np.linspace(0, 1, 6):
            out.append((1 - s) ** 2 * p0 + 2 * s * (1 - s) * v + s ** 2 * p2)
    out.append(poly[-1])
    out = np.asarray(out)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(out, axis=0), axis=1) > 1e-6])
    return out[keep]


def _route_tree(route: np.ndarray, step: float = 2.0) -> cKDTree:
    pts = [route[:1]]
    for a, b in zip(route[:-1], route[1:]):
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        pts.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return cKDTree(np.concatenate(pts))


def _in_corridor(prims: Primitives, route: np.ndarray, width: float) -> Primitives:
    d, _ = _route_tree(route, 4.0).query(prims.center[:, :2])
    return prims.take(np.flatnonzero(d - prims.bounding_radius() <= width))


def _tree(b: PrimitiveBuilder, rng, xy: np.ndarray, ground: np.ndarray, *, radius, height, lean, conifer,
          canopy_change: int = CANOPY):
    """Trunks (leaning capped cylinders) with ellipsoid canopies at xy [n, 2] on ground [n]."""
    n = len(xy)
    if n == 0:
        return
    tilt = np.minimum(np.abs(rng.normal(0, lean, n)), 0.25)
    az = rng.uniform(0, 2 * np.pi, n)
    rot = rot_z(az) @ rot_y(tilt)
    axis = rot[:, :, 2]
    sink = 0.4
    length = height + sink
    base = np.concatenate([xy, (ground - sink)[:, None]], 1)
    b.add(CYLINDER, base + axis * (length / 2)[:, None], np.stack([radius, radius, length / 2], 1), rot=rot,
          material="bark")
    top = base + axis * length[:, None]
    # Conifers: narrow, tall crowns; broadleaf: wide, flat ones. Crowns stay above 3 m.
    rc = np.where(conifer, rng.uniform(1.0, 2.0, n) + 2 * radius, rng.uniform(2.0, 3.8, n) + 3 * radius)
    vc = np.where(conifer, np.minimum(0.4 * height, (height - 3.0) / 2), np.minimum(rng.uniform(1.2, 2.5, n),
                                                                                    (height - 3.0) / 1.7))
    has = vc > 0.5
    centre = top - np.stack([np.zeros(n), np.zeros(n), np.where(conifer, vc, 0.7 * vc)], 1)
    b.add(ELLIPSOID, centre[has], np.stack([rc, rc * rng.uniform(0.8, 1.2, n), vc], 1)[has],
          yaw=rng.uniform(0, np.pi, n)[has], material="foliage", change=canopy_change)


# ----------------------------------------------------------------------------------------------
# Urban: blocks of buildings on a jittered road grid, flat ground.


def _urban(seed: int, route_length: float) -> World:
    rng = np.random.default_rng([seed, 101])
    n = int(np.clip(np.ceil(2 * np.sqrt(route_length / 100.0)), 4, 18)) + 2
    xs, ys = _grid_lines(rng, n, (70, 130)), _grid_lines(rng, n, (60, 120))
    wx, wy = rng.uniform(11, 16, n), rng.uniform(11, 16, n)
    route = _grid_walk(rng, xs, ys, route_length)
    height_field, kind_field = _field(rng, 4, (300, 900)), _field(rng, 4, (200, 600))
    b = PrimitiveBuilder()
    for i in range(n - 1):
        for j in range(n - 1):
            x0, x1 = xs[i] + wx[i] / 2, xs[i + 1] - wx[i + 1] / 2
            y0, y1 = ys[j] + wy[j] / 2, ys[j + 1] - wy[j + 1] / 2
            _urban_block(b, rng, x0, x1, y0, y1, height_field, kind_field)
    prims = _in_corridor(b.build(), route, _CORRIDOR)
    return World("urban", seed, prims, _flat("asphalt"), route, lane_offset=1.0, spacing=1.5, speed=8.0)


def _edges(x0, x1, y0, y1):
    """The four block edges as (start [2], unit direction [2], length, inward normal [2])."""
    c = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    out = []
    for k in range(4):
        a, bb = np.array(c[k]), np.array(c[(k + 1) % 4])
        u = (bb - a) / np.linalg.norm(bb - a)
        out.append((a, u, float(np.linalg.norm(bb - a)), np.array([-u[1], u[0]])))
    return out


def _urban_block(b, rng, x0, x1, y0, y1, height_field, kind_field):
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    # Sidewalk and lot: one slab 15 cm above the road, whose edge is the curb.
    b.add(BOX, [cx, cy, 0.075], [(x1 - x0) / 2, (y1 - y0) / 2, 0.075], material="concrete")
    hscale = float(np.exp(0.7 * height_field(np.array([[cx, cy]]))[0]))
    style = rng.random()
    residential = kind_field(np.array([[cx, cy]]))[0] < -0.2
    occupancy = rng.uniform(0.15, 0.85)
    for a, u, length, inward in _edges(x0, x1, y0, y1):
        yaw = np.arctan2(u[1], u[0])
        # Parked cars along the kerb, in the road.
        slots = np.arange(4.0, length - 4.0, 6.5)
        s = slots[rng.random(len(slots)) < occupancy]
        xy = a + u * s[:, None] - inward * 1.2
        b.add(BOX, np.concatenate([xy, np.full((len(s), 1), 0.78)], 1), [2.2, 0.9, 0.75],
              yaw=yaw + rng.normal(0, 0.03, len(s)), material="metal", change=CAR)
        # Poles (street lights, signs) on the sidewalk.
        sp = np.cumsum(rng.uniform(18, 40, 8))
        sp = sp[sp < length - 2]
        xy = a + u * sp[:, None] + inward * 0.6
        h = rng.uniform(4.5, 9.0, len(sp))
        r = rng.uniform(0.08, 0.18, len(sp))
        b.add(CYLINDER, np.concatenate([xy, (h / 2 + 0.15)[:, None]], 1), np.stack([r, r, h / 2], 1),
              material="painted")
        lamp = rng.random(len(sp)) < 0.4
        head = xy[lamp] + inward * 0.0
        b.add(BOX, np.concatenate([head, (h[lamp] + 0.1)[:, None]], 1), [0.5, 0.25, 0.2], yaw=yaw,
              material="metal")
        if rng.random() < 0.35:  # a row of street trees
            st = np.arange(rng.uniform(3, 8), length - 3, rng.uniform(8, 14))
            xy = a + u * st[:, None] + inward * 1.6
            _tree(b, rng, xy, np.full(len(st), 0.15), radius=rng.uniform(0.12, 0.2, len(st)),
                  height=rng.uniform(4.5, 8.0, len(st)), lean=0.03, conifer=np.zeros(len(st), bool))
    lx0, lx1, ly0, ly1 = x0 + 3, x1 - 3, y0 + 3, y1 - 3
    if style < 0.1:  # park
        m = rng.poisson(0.004 * (lx1 - lx0) * (ly1 - ly0))
        xy = np.stack([rng.uniform(lx0, lx1, m), rng.uniform(ly0, ly1, m)], 1)
        _tree(b, rng, xy, np.full(m, 0.15), radius=rng.uniform(0.15, 0.45, m), height=rng.uniform(6, 16, m),
              lean=0.05, conifer=rng.random(m) < 0.3)
        return
    if style < 0.18:  # car park
        rows = np.arange(ly0 + 3, ly1 - 3, 6.0)
        cols = np.arange(lx0 + 2, lx1 - 2, 2.7)
        gx, gy = np.meshgrid(cols, rows)
        here = rng.random(gx.size) < 0.6
        xy = np.stack([gx.ravel(), gy.ravel()], 1)[here]
        b.add(BOX, np.concatenate([xy, np.full((len(xy), 1), 0.9)], 1), [0.9, 2.2, 0.75],
              yaw=rng.normal(0, 0.03, len(xy)), material="metal", change=CAR)
        return
    # Buildings along each edge of the lot; they may overlap at the corners (a union is fine).
    for a, u, length, inward in _edges(lx0, lx1, ly0, ly1):
        yaw = np.arctan2(u[1], u[0])
        depth_max = max(min(25.0, 0.5 * min(lx1 - lx0, ly1 - ly0)), 6.0)
        s = rng.uniform(0, 6)
        while s < length - 6:
            front = min(rng.uniform(8, 35), length - s)
            if front < 5:
                break
            depth = rng.uniform(6, depth_max)
            setback = rng.uniform(0, 3) if residential else rng.uniform(0, 1)
            height = float(np.clip(rng.lognormal(np.log(11.0 * hscale), 0.5), 3.5, 70))
            if residential:
                height = min(height, rng.uniform(4, 10))
            mid = a + u * (s + front / 2) + inward * (setback + depth / 2)
            mat = ["concrete", "brick", "glass", "painted"][rng.integers(4)]
            b.add(BOX, [mid[0], mid[1], 0.15 + height / 2], [front / 2, depth / 2, height / 2], yaw=yaw,
                  material=mat)
            if rng.random() < 0.2 and height > 8:  # a set-back upper storey
                extra = rng.uniform(3, 15)
                b.add(BOX, [mid[0], mid[1], 0.15 + height + extra / 2],
                      [front / 2 * rng.uniform(0.4, 0.8), depth / 2 * rng.uniform(0.4, 0.8), extra / 2], yaw=yaw,
                      material=mat)
            gap = float(np.clip(rng.exponential(3.0), 0, 12))
            if residential and gap > 1.5:  # front wall across the gap
                w = a + u * (s + front + gap / 2) + inward * 0.4
                wh = rng.uniform(0.8, 2.2)
                b.add(BOX, [w[0], w[1], 0.15 + wh / 2], [gap / 2, 0.12, wh / 2], yaw=yaw, material="brick")
            s += front + gap


# ----------------------------------------------------------------------------------------------
# Forest: rolling terrain, trunks, canopies, understorey, fallen logs, rocks; a narrow track.


def _forest_terrain(rng) -> Terrain:
    amp = np.array([4.0, 2.5, 1.5, 0.8, 0.4, 0.25])
    lam = np.array([420.0, 230.0, 120.0, 60.0, 30.0, 16.0]) * rng.uniform(0.85, 1.15, 6)
    ang = rng.uniform(0, 2 * np.pi, 6)
    wave = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / lam)[:, None]
    return Terrain(0.0, amp, wave, rng.uniform(0, 2 * np.pi, 6), MATERIAL_IDS["soil"])


def _wander(rng, length: float, step: float, bound: float, sigma: float) -> np.ndarray:
    """A smooth random path that turns gently and is pulled back when it strays beyond `bound`."""
    n = int(np.ceil(length / step)) + 1
    pts, heading, turn = [np.zeros(2)], rng.uniform(0, 2 * np.pi), 0.0
    for _ in range(n - 1):
        p = pts[-1]
        r = np.linalg.norm(p)
        if r > bound:  # steer towards the centre, harder the farther out
            home = np.arctan2(-p[1], -p[0])
            err = np.angle(np.exp(1j * (home - heading)))
            turn += 0.02 * err * min((r - bound) / bound, 1.0) * 5
        turn = 0.8 * turn + rng.normal(0, sigma)
        heading += np.clip(turn, -0.3, 0.3)
        pts.append(p + step * np.array([np.cos(heading), np.sin(heading)]))
    return np.asarray(pts)


def _scatter(rng, route, density: float, keep_out: float, width: float, prob=None):
    """Poisson points within `width` of the route but not within `keep_out`; thinned by `prob(xy)`."""
    lo, hi = route.min(0) - width, route.max(0) + width
    m = rng.poisson(density * np.prod(hi - lo))
    xy = rng.uniform(lo, hi, (m, 2))
    d, _ = _route_tree(route).query(xy)
    keep = (d <= width) & (d >= keep_out)
    if prob is not None:
        keep &= rng.random(m) < prob(xy)
    return xy[keep], d[keep]


def _forest(seed: int, route_length: float) -> World:
    rng = np.random.default_rng([seed, 202])
    terrain = _forest_terrain(rng)
    route = _wander(rng, route_length, 4.0, bound=max(150.0, 0.12 * route_length), sigma=0.05)
    width = 75.0  # trunks and bushes occlude the view well before this
    dens, conif, under = (_field(rng, 5, w) for w in ((120, 500), (200, 700), (60, 300)))
    b = PrimitiveBuilder()
    xy, d = _scatter(rng, route, 0.06, 1.8, width, lambda p: np.clip(0.55 + 0.45 * dens(p), 0.08, 1.0))
    n = len(xy)
    radius = np.clip(rng.lognormal(np.log(0.16), 0.45, n), 0.05, 0.8)
    height = np.clip(7 + 30 * radius + rng.normal(0, 3, n), 4, 32)
    conifer = rng.random(n) < np.clip(0.5 + 0.5 * conif(xy), 0.05, 0.95)
    _tree(b, rng, xy, terrain.height(xy), radius=radius, height=height, lean=0.07, conifer=conifer)
    # Understorey bushes: keep clear of the track (radius + clearance).
    xy, d = _scatter(rng, route, 0.05, 1.2, width, lambda p: np.clip(0.5 + 0.5 * under(p), 0.05, 1.0))
    m = len(xy)
    rxy = rng.uniform(0.35, 1.3, (m, 2))
    rz = rng.uniform(0.3, 0.9, m)
    ok = d > rxy.max(1) + 1.2
    b.add(ELLIPSOID, np.concatenate([xy, (terrain.height(xy) + 0.6 * rz)[:, None]], 1)[ok],
          np.concatenate([rxy, rz[:, None]], 1)[ok], yaw=rng.uniform(0, np.pi, m)[ok], material="foliage",
          change=BUSH)
    # Fallen logs lying along the ground.
    xy, d = _scatter(rng, route, 0.003, 2.0, width)
    m = len(xy)
    r, hl = rng.uniform(0.12, 0.35, m), rng.uniform(1.5, 5.0, m)
    ok = d > hl + 1.0
    yaw = rng.uniform(0, np.pi, m)
    b.add(CYLINDER, np.concatenate([xy, (terrain.height(xy) + 0.8 * r)[:, None]], 1)[ok],
          np.stack([r, r, hl], 1)[ok], rot=(rot_z(yaw) @ rot_y(np.full(m, np.pi / 2)))[ok], material="wood")
    # Rocks, partly buried.
    xy, d = _scatter(rng, route, 0.002, 2.5, width)
    m = len(xy)
    rr = rng.uniform(0.3, 1.2, (m, 3)) * np.array([1.0, 1.0, 0.6])
    ok = d > rr.max(1) + 1.0
    b.add(ELLIPSOID, np.concatenate([xy, (terrain.height(xy) + 0.2 * rr[:, 2])[:, None]], 1)[ok], rr[ok],
          yaw=rng.uniform(0, np.pi, m)[ok], material="rock")
    return World("forest", seed, b.build(), terrain, route, lane_offset=0.4, spacing=1.5, speed=1.2)


# ----------------------------------------------------------------------------------------------
# Campus: large buildings among lawns and trees on a coarse path grid, flat ground.


def _campus(seed: int, route_length: float) -> World:
    rng = np.random.default_rng([seed, 303])
    n = int(np.clip(np.ceil(2 * np.sqrt(route_length / 150.0)), 4, 14)) + 2
    xs, ys = _grid_lines(rng, n, (110, 190)), _grid_lines(rng, n, (100, 170))
    route = _grid_walk(rng, xs, ys, route_length)
    b = PrimitiveBuilder()
    for i in range(n - 1):
        for j in range(n - 1):
            x0, x1, y0, y1 = xs[i] + 3, xs[i + 1] - 3, ys[j] + 3, ys[j + 1] - 3
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            foot = []
            for _ in range(rng.integers(1, 4)):
                fx, fy = rng.uniform(12, 35), rng.uniform(8, 22)
                if 2 * fx > x1 - x0 - 20 or 2 * fy > y1 - y0 - 20:
                    continue
                px = rng.uniform(x0 + fx + 8, x1 - fx - 8)
                py = rng.uniform(y0 + fy + 8, y1 - fy - 8)
                h = rng.uniform(6, 24)
                b.add(BOX, [px, py, h / 2], [fx, fy, h / 2], yaw=rng.normal(0, 0.3),
                      material=["concrete", "brick", "glass"][rng.integers(3)])
                foot.append((px, py, np.hypot(fx, fy) + 3))
            m = rng.poisson(0.003 * (x1 - x0) * (y1 - y0))
            xy = np.stack([rng.uniform(x0 + 4, x1 - 4, m), rng.uniform(y0 + 4, y1 - 4, m)], 1)
            for px, py, rad in foot:
                xy = xy[np.hypot(xy[:, 0] - px, xy[:, 1] - py) > rad]
            _tree(b, rng, xy, np.zeros(len(xy)), radius=rng.uniform(0.15, 0.5, len(xy)),
                  height=rng.uniform(6, 18, len(xy)), lean=0.05, conifer=rng.random(len(xy)) < 0.4)
            for a, u, length, inward in _edges(x0, x1, y0, y1):
                sp = np.arange(rng.uniform(5, 20), length - 5, rng.uniform(25, 40))
                xy = a + u * sp[:, None] + inward * 1.0
                b.add(CYLINDER, np.concatenate([xy, np.full((len(sp), 1), 2.0)], 1), [0.08, 0.08, 2.0],
                      material="painted")
                if rng.random() < 0.5:
                    st = np.arange(rng.uniform(3, 8), length - 3, rng.uniform(9, 15))
                    xy = a + u * st[:, None] + inward * 3.0
                    _tree(b, rng, xy, np.zeros(len(st)), radius=rng.uniform(0.12, 0.3, len(st)),
                          height=rng.uniform(5, 12, len(st)), lean=0.03, conifer=rng.random(len(st)) < 0.3)
                if rng.random() < 0.15:  # bikes / benches by the path
                    st = np.arange(2, min(length - 2, 14), 1.0)
                    xy = a + u * st[:, None] + inward * 1.8
                    b.add(BOX, np.concatenate([xy, np.full((len(st), 1), 0.45)], 1), [0.3, 0.9, 0.45],
                          yaw=np.arctan2(u[1], u[0]), material="metal", change=CAR)
    prims = _in_corridor(b.build(), route, _CORRIDOR)
    return World("campus", seed, prims, _flat("grass"), route, lane_offset=0.5, spacing=1.5, speed=1.5)
