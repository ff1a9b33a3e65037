"""Pictures of the synthetic worlds: a top-down map with the runs, and one scan per sensor.

  python -m geoadapt_jax.data.synthetic.plot --out docs/img/

writes synthetic_urban.png, synthetic_forest.png (map of the stretch the demo runs cover, with
the runs and the held-out test regions), synthetic_scans.png (one scan of each sensor, seen
from above, coloured by height) and revisit_forest.png, revisit_urban.png (one place in two
runs: the scene from above and the scan taken there, before and after the changes between runs).
"""

from __future__ import annotations

import argparse
import pathlib

import jax
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import PolyCollection  # noqa: E402
from scipy.spatial import ConvexHull  # noqa: E402

from geoadapt_jax import atomic  # noqa: E402
from geoadapt_jax.data.synthetic.generate import route_length_for  # noqa: E402
from geoadapt_jax.data.synthetic.primitives import BOX, CYLINDER, FERN, KIND_NAMES, MATERIALS  # noqa: E402
from geoadapt_jax.data.synthetic.raycast import ScanCaster  # noqa: E402
from geoadapt_jax.data.synthetic.trajectory import held_out_regions, make_runs  # noqa: E402
from geoadapt_jax.data.synthetic.worlds import make_world  # noqa: E402

_COLOURS = {"asphalt": "0.3", "concrete": "0.55", "brick": "#b5651d", "glass": "#6fa8dc", "metal": "#cc0000",
            "painted": "#f1c232", "bark": "#5b3a1a", "foliage": "#38761d", "wood": "#8b5a2b", "rock": "0.45",
            "soil": "#a0855b", "grass": "#93c47d", "cloth": "#8e44ad"}


def _footprints(prims) -> list[np.ndarray]:
    """[n] polygons ([m, 2] world xy) of the primitives seen from above."""
    polys = []
    ring = np.linspace(0, 2 * np.pi, 20, endpoint=False)
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    for c, r, h, k in zip(prims.center, prims.rot, prims.half, prims.kind):
        if k == BOX or (k == CYLINDER and abs(r[2, 2]) < 0.9):
            pts = (corners * h) @ r.T + c
            polys.append(pts[ConvexHull(pts[:, :2]).vertices, :2])
        else:
            local = np.stack([np.cos(ring) * h[0], np.sin(ring) * h[1], np.zeros_like(ring)], 1)
            polys.append((local @ r.T + c)[:, :2])
    return polys


def plot_world(name: str, path: pathlib.Path, *, seed: int = 0, runs: int = 4, scans_per_run: int = 500):
    world = make_world(name, seed, route_length=route_length_for(scans_per_run))
    traj = make_runs(world, runs, scans_per_run, seed, "vlp16" if name == "forest" else "hdl64")
    xy = np.concatenate([r.poses[:, :2, 3] for r in traj])
    lo, hi = xy.min(0) - 60, xy.max(0) + 60
    prims, valid = world.primitives_for_run(0)
    near = valid & np.all((prims.center[:, :2] > lo) & (prims.center[:, :2] < hi), axis=1)
    prims = prims.take(np.flatnonzero(near))
    order = np.argsort(prims.center[:, 2] + prims.half[:, 2])  # draw low things first
    prims = prims.take(order)
    names = list(MATERIALS)
    fig, ax = plt.subplots(figsize=(10, 10 * (hi[1] - lo[1]) / (hi[0] - lo[0]) + 0.5))
    if len(world.terrain.amp):
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 200), np.linspace(lo[1], hi[1], 200))
        z = world.height(np.stack([gx, gy], -1))
        ax.contourf(gx, gy, z, levels=20, cmap="Greys", alpha=0.35)
    ax.add_collection(PolyCollection(_footprints(prims), facecolors=[_COLOURS[names[m]] for m in prims.material],
                                     edgecolors="none", alpha=0.8))
    for i, r in enumerate(traj):
        ax.plot(r.poses[:, 0, 3], r.poses[:, 1, 3], lw=1.0, label=f"run {i}{' (reverse)' if r.reverse else ''}")
    for x, y, rad in held_out_regions(world, scans_per_run):
        ax.add_patch(plt.Circle((x, y), rad, fill=False, ls="--", color="k"))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    kinds = ", ".join(f"{np.sum(world.primitives.kind == k)} {KIND_NAMES[k]}es" if k == BOX else
                      f"{np.sum(world.primitives.kind == k)} {KIND_NAMES[k]}s" for k in range(3))
    ax.set_title(f"{name} world (seed {seed}): {kinds}; dashed = test regions")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    atomic.write_figure(path, fig, dpi=110)
    plt.close(fig)


def plot_scans(path: pathlib.Path, *, seed: int = 0):
    cases = [("urban", "hdl64"), ("urban", "os1_64"), ("campus", "hdl32"), ("forest", "vlp16")]
    fig, axes = plt.subplots(1, 4, figsize=(20, 5.4))
    for ax, (w, s) in zip(axes, cases):
        world = make_world(w, seed, route_length=route_length_for(500))
        pose = make_runs(world, 1, 500, seed, s)[0].poses[120]
        prims, valid = world.primitives_for_run(0)
        scan = ScanCaster(prims, valid, world.terrain, s).cast(pose, jax.random.key(seed))
        pts = scan.points()
        r = np.linalg.norm(pts[:, :3], axis=1)
        ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=0.3, cmap="viridis", vmin=-2.5, vmax=8)
        ax.set_aspect("equal")
        lim = 60 if w != "forest" else 40
        ax.set_xlim(-lim, lim)
        ax.set_ylim(-lim, lim)
        ax.set_title(f"{w} / {s}: {len(pts)} points, 90% within {np.percentile(r, 90):.0f} m", fontsize=10)
    fig.tight_layout()
    atomic.write_figure(path, fig, dpi=100)
    plt.close(fig)


def plot_revisit(name: str, path: pathlib.Path, *, seed: int = 0, runs: tuple[int, int] = (0, 1),
                 scans_per_run: int = 500, at: float = 0.5, half: float = 25.0, dpi: int = 70):
    """One place (the scan nearest `at` of the covered route) in two runs of the realistic world.

    Top row: the scene from above within `half` m (primitives of each run, the run's track);
    bottom row: the scan each run took there, in world coordinates, coloured by height.
    """
    from geoadapt_jax.data.synthetic.revisits import leafiness

    sensor = "vlp16" if name == "forest" else "hdl64"
    world = make_world(name, seed, route_length=route_length_for(scans_per_run))
    traj = make_runs(world, max(runs) + 1, scans_per_run, seed, sensor)
    centre = traj[runs[0]].poses[int(at * scans_per_run), :2, 3]
    lo, hi = centre - half, centre + half
    names = list(MATERIALS)
    fig, axes = plt.subplots(2, 2, figsize=(9, 9))
    for col, r in enumerate(runs):
        prims, valid = world.primitives_for_run(r)
        near = valid & np.all(np.abs(prims.center[:, :2] - centre) < half + prims.bounding_radius()[:, None], axis=1)
        por = world.porosity_for_run(r)
        por = np.zeros(prims.count) if por is None else por
        idx = np.flatnonzero(near)
        idx = idx[np.argsort(prims.center[idx, 2] + prims.half[idx, 2])]
        sub, por = prims.take(idx), por[idx]
        ax = axes[0, col]
        if len(world.terrain.amp):
            gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], 80), np.linspace(lo[1], hi[1], 80))
            ax.contourf(gx, gy, world.terrain_for_run(r).height(np.stack([gx, gy], -1)), levels=15, cmap="Greys",
                        alpha=0.35)
        # Bare crowns (mostly gaps) in outline, the seasonal ground layer in a lighter green.
        colour = [_COLOURS[names[m]] if c != FERN else "#9fd17a" for m, c in zip(sub.material, sub.change)]
        bare = por > 0.9
        ax.add_collection(PolyCollection(_footprints(sub), facecolors=[("none" if b else c) for b, c in zip(bare, colour)],
                                         edgecolors=[(c if b else "none") for b, c in zip(bare, colour)], alpha=0.75))
        xy = traj[r].poses[:, :2, 3]
        ax.plot(xy[:, 0], xy[:, 1], "k-", lw=1.0)
        k = int(np.argmin(np.linalg.norm(xy - centre, axis=1)))
        pose = traj[r].poses[k]
        e = traj[r].sensor
        title = f"run {r}" + (f", leafiness {leafiness(r):.2f}" if name == "forest" else "")
        ax.set_title(f"{title}\nmount {e.mount_offset * 100:+.0f} cm, tilt ({e.tilt_deg[0]:+.1f}, "
                     f"{e.tilt_deg[1]:+.1f}) deg", fontsize=9)
        caster = ScanCaster(prims, valid, world.terrain_for_run(r), sensor, effects=e,
                            porosity=world.porosity_for_run(r))
        scan = caster.cast(pose, jax.random.fold_in(jax.random.key(seed), k))
        pts = scan.xyz[scan.valid].astype(np.float64) @ pose[:3, :3].T + pose[:3, 3]
        inside = np.all(np.abs(pts[:, :2] - centre) < half, axis=1)
        ground = world.height(pts[inside, :2])
        axes[1, col].scatter(pts[inside, 0], pts[inside, 1], c=pts[inside, 2] - ground, s=0.4, cmap="viridis",
                             vmin=-0.5, vmax=8)
        axes[1, col].plot(pose[0, 3], pose[1, 3], "r^", ms=7)
        axes[1, col].set_title(f"run {r}: scan {k}, {int(scan.valid.sum())} points (height above ground)",
                               fontsize=9)
        for ax in axes[:, col]:
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            ax.tick_params(labelsize=7)
    fig.suptitle(f"{name} (seed {seed}): the same place in runs {runs[0]} and {runs[1]}", fontsize=11)
    fig.tight_layout()
    atomic.write_figure(path, fig, dpi=dpi)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m geoadapt_jax.data.synthetic.plot")
    ap.add_argument("--out", default="docs/img/")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("urban", "forest"):
        plot_world(name, out / f"synthetic_{name}.png", seed=a.seed)
    plot_scans(out / "synthetic_scans.png", seed=a.seed)
    plot_revisit("forest", out / "revisit_forest.png", seed=a.seed, runs=(0, 1))
    plot_revisit("urban", out / "revisit_urban.png", seed=a.seed, runs=(0, 2), half=35.0)
    print(f"wrote {out}/synthetic_{{urban,forest,scans}}.png and {out}/revisit_{{forest,urban}}.png")


if __name__ == "__main__":
    main()
