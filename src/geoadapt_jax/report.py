"""What a run leaves for people to read: results.json, report.md and plots/*.png.

``write_report(workdir, results, extras)`` writes ``results.json`` (schema in the design's
ARCHITECTURE.md) and ``report.md``: a table laid out like the paper's
Tables II / III (rows = methods, R@1 / R@5 / R@1%; the run named in the section title), this
run beside the paper's averages for the same kind of shift, the pseudo-label statistics, the
timings and the evaluation protocol. Plots are drawn from ``extras`` with the ``plot_*``
functions, which take plain arrays so a runner can also call them directly (each has a
``*_figure`` twin that returns the unsaved figure):

* ``plot_distance_histograms``: L2 distances of positive / negative pairs before and after
  adaptation (paper Fig. 2);
* ``plot_pseudo_label_distances``: ground-truth distances of the pseudo-label positives and
  negatives, and their precision against the distance threshold (Fig. 3);
* ``plot_precision_recall``: precision-recall curves of every method in one plot (Fig. 4);
* ``plot_correspondences``: pairs seen from above with their correspondences coloured by inlier
  probability (leading-eigenvector value);
* ``plot_paper_comparison``: each method's R@1 beside the paper's (``PAPER_RESULTS``);
* ``plot_ablation``: the sorting / scaling ablation (Table IV) as grouped bars.

Every file is written atomically (``geoadapt_jax.atomic``), plots and report.md first and
results.json last. Matplotlib is used through ``matplotlib.figure.Figure`` (Agg canvas, the
constrained layout), never pyplot, so no global backend state is touched. Nothing here
computes a metric.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

__all__ = [
    "METHODS",
    "METHOD_NAMES",
    "PAPER_RESULTS",
    "PAPER_SOURCE",
    "ablation_figure",
    "correspondences_figure",
    "distance_histograms_figure",
    "layout_problems",
    "paper_comparison_figure",
    "paper_shift",
    "paper_table",
    "plot_ablation",
    "plot_correspondences",
    "plot_distance_histograms",
    "plot_paper_comparison",
    "plot_precision_recall",
    "plot_pseudo_label_distances",
    "precision_recall_figure",
    "pseudo_label_figure",
    "results_table",
    "validate_results",
    "write_report",
]

METHODS = ("scancontext", "source_only", "source_only_sgv", "geoadapt", "geoadapt_sgv", "supervised")
METHOD_NAMES = {
    "scancontext": "ScanContext",
    "source_only": "Source only",
    "source_only_sgv": "Source only + SGV",
    "geoadapt": "GeoAdapt",
    "geoadapt_sgv": "GeoAdapt + SGV",
    "supervised": "Supervised (target ground truth)",
}
METRICS = ("R@1", "R@5", "R@1%")
# The paper's averages (Knights et al., RA-L 2023, GeoAdapt): Table II "moderate" shifts
# (KITTI/MulRan -> ALITA/NCLT) and Table III "severe" shifts (KITTI/MulRan -> Wild-Places V/K),
# column "Average", R@1 / R@5 / R@1%, keyed by the method of this project that corresponds:
# the paper's source-only model of the same recipe is LoGG3D-Net, its SGV baseline LoGG3D-Net+SGV.
PAPER_SOURCE = {"moderate": "Table II average", "severe": "Table III average"}
PAPER_RESULTS = {
    "moderate": {
        "scancontext": ("ScanContext", (60.39, 73.31, 67.24)),
        "source_only": ("LoGG3D-Net", (52.02, 70.41, 68.98)),
        "source_only_sgv": ("LoGG3D-Net+SGV", (72.47, 78.16, 78.72)),
        "geoadapt": ("GeoAdapt", (83.99, 93.40, 96.81)),
        "geoadapt_sgv": ("GeoAdapt+SGV", (90.17, 95.78, 96.78)),
    },
    "severe": {
        "scancontext": ("ScanContext", (36.21, 51.18, 63.86)),
        "source_only": ("LoGG3D-Net", (5.91, 15.08, 32.05)),
        "source_only_sgv": ("LoGG3D-Net+SGV", (17.76, 23.99, 32.05)),
        "geoadapt": ("GeoAdapt", (50.56, 76.77, 92.67)),
        "geoadapt_sgv": ("GeoAdapt+SGV", (64.88, 84.21, 92.67)),
    },
}
# Target dataset kinds of the paper and their shift from an urban source.
TARGET_SHIFT = {"alita": "moderate", "nclt": "moderate", "wild_places": "severe"}
PSEUDO_KEYS = ("anchors", "positives", "negatives", "excluded_anchors", "positive_precision", "negative_precision")

DEFAULT_PROTOCOL = (
    "L2 retrieval of global descriptors, queries against a database of other traversals; "
    "Recall@N for N = 1, 5 and 1% of the database (top max(round(B/100), 1)); a query is "
    "correct if a retrieved cloud lies within the radius (5 m ALITA, 3 m otherwise); queries "
    "without any database cloud within the radius are left out. See docs/evaluation.md."
)


def _jsonable(x):
    """Plain JSON values: numpy scalars/arrays to Python, NaN/inf to null."""
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.bool_, bool)):
        return bool(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    return x


def validate_results(results: dict) -> dict:
    """Check ``results`` against the results.json schema; return it as plain JSON values.

    Raises ValueError naming the missing or unexpected entry.
    """
    for key in ("experiment", "source", "target", "methods"):
        if key not in results:
            raise ValueError(f"results: missing key {key!r} (schema: experiment, source, target, methods,"
                             f" pseudo_labels, timings_s)")
    for name, rec in results["methods"].items():
        if name not in METHODS:
            raise ValueError(f"results.methods: unknown method {name!r}; expected one of {METHODS}")
        missing = [m for m in METRICS if m not in rec]
        if missing:
            raise ValueError(f"results.methods.{name}: missing {missing} (have {sorted(rec)})")
    pseudo = results.get("pseudo_labels")
    if pseudo is not None:
        missing = [k for k in PSEUDO_KEYS if k not in pseudo]
        if missing:
            raise ValueError(f"results.pseudo_labels: missing {missing}")
    out = dict(results)
    out.setdefault("pseudo_labels", None)
    out.setdefault("timings_s", {})
    return _jsonable(out)


def _atomic_write_text(path: pathlib.Path, text: str) -> None:
    from geoadapt_jax import atomic

    atomic.write_text(path, text)


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2f}"


def paper_shift(target) -> str | None:
    """The paper's kind of domain shift for a target dataset config: "moderate" (urban ->
    urban or campus: ALITA, NCLT; Table II), "severe" (urban -> natural: Wild-Places; Table
    III), or None where the paper has no such target.

    Args:
      target: the config's target section (``kind``, for ``"synthetic"`` also
        ``generate.world``): a ConfigDict or dict.
    """
    get = target.get if hasattr(target, "get") else (lambda k, d=None: getattr(target, k, d))
    kind = get("kind")
    if kind == "synthetic":
        gen = get("generate") or {}
        world = gen.get("world") if hasattr(gen, "get") else None
        return {"forest": "severe", "urban": "moderate", "campus": "moderate"}.get(world)
    return TARGET_SHIFT.get(kind)


def _short_table(runs, metrics=METRICS) -> str:
    # One run: short headers (the run is named in the section title); several: the run named
    # once, at the first column of its group.
    runs = [runs] if isinstance(runs, dict) else list(runs)
    methods = [m for m in METHODS if any(m in r["methods"] for r in runs)]
    groups = [f"{r['source']}→{r['target']}" for r in runs]
    cols = [[(r["methods"].get(m) or {}).get(k) for m in methods] for r in runs for k in metrics]
    if len(runs) > 1:
        groups.append("Average")
        for k in metrics:
            col = []
            for m in methods:
                vals = [r["methods"][m][k] for r in runs if m in r["methods"] and r["methods"][m].get(k) is not None]
                col.append(float(np.mean(vals)) if vals else None)
            cols.append(col)
    best = []
    for col in cols:
        vals = [v for v in col if v is not None and math.isfinite(v)]
        best.append(max(vals) if vals else None)
    if len(runs) == 1:
        names = list(metrics)
    else:
        names = [f"{g} {k}" if i == 0 else k for g in groups for i, k in enumerate(metrics)]
    head = "| Method | " + " | ".join(names) + " |"
    sep = "|---|" + "---:|" * len(cols)
    lines = [head, sep]
    for i, m in enumerate(methods):
        cells = []
        for col, b in zip(cols, best):
            v = col[i]
            s = _fmt(v)
            cells.append(f"**{s}**" if v is not None and b is not None and v == b else s)
        lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def results_table(runs) -> str:
    """Markdown table in the layout of the paper's Tables II / III.

    Args:
      runs: a results dict or a list of them (one per SOURCE->TARGET); rows are the methods
        present in any run (in the order of ``METHODS``); with several runs an Average column
        (mean over the runs that report the method) is added. The best value of each column is
        in bold. One run: the headers are R@1 / R@5 / R@1% (name the run in the title); several:
        each group of three is named once, at its first column ("KITTI→NCLT R@1 | R@5 | R@1%").
    """
    return _short_table(runs)


def paper_table(methods: dict, shift: str | None) -> str:
    """Markdown table of this run's R@1 / R@5 / R@1% beside the paper's for the same shift.

    Args:
      methods: results["methods"] ({name: {"R@1", "R@5", "R@1%"}}, percent).
      shift: "moderate" or "severe" (``paper_shift``); None gives "".
    """
    if shift not in PAPER_RESULTS:
        return ""
    paper = PAPER_RESULTS[shift]
    lines = ["| Method | R@1 | R@5 | R@1% | paper method | paper R@1 | paper R@5 | paper R@1% |",
             "|---|---:|---:|---:|---|---:|---:|---:|"]
    for m in METHODS:
        if m not in methods and m not in paper:
            continue
        ours = [_fmt((methods.get(m) or {}).get(k)) for k in METRICS]
        name, vals = paper.get(m, ("-", (None, None, None)))
        lines.append(f"| {METHOD_NAMES[m]} | " + " | ".join(ours) + f" | {name} | "
                     + " | ".join(_fmt(v) for v in vals) + " |")
    return "\n".join(lines)


def _figure(ncols=1, width=5.0, height=4.0):
    from matplotlib.figure import Figure

    # Constrained layout makes room for titles, legends and colorbars instead of letting them
    # overlap the axes beside them (tight_layout does not account for a colorbar's axes).
    fig = Figure(figsize=(width * ncols, height), dpi=100, layout="constrained")
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _save(fig, path) -> pathlib.Path:
    import io as _io

    from geoadapt_jax import atomic, faults

    path = pathlib.Path(path)
    buf = _io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".").lower() or "png")
    atomic.write_bytes(path, buf.getvalue())  # a killed run never leaves half a PNG under its name
    faults.point(f"report-plot:{path.name}")
    return path


def _wrap(text: str, width: int = 48) -> str:
    import textwrap

    return "\n".join(textwrap.wrap(str(text), width)) or str(text)


def layout_problems(fig) -> list[str]:
    """Titles of a drawn figure that are cut off or covered: each axes' title and the figure's
    suptitle must lie inside the figure and overlap no other axes (colorbars included) and no
    other title. Returns one line per problem (empty: none)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = fig.canvas if isinstance(fig.canvas, FigureCanvasAgg) else FigureCanvasAgg(fig)
    canvas.draw()
    renderer = canvas.get_renderer()
    box = fig.bbox
    texts = [(f"title of axes {i} {ax.get_title()!r}", ax.title, ax) for i, ax in enumerate(fig.axes) if ax.get_title()]
    if getattr(fig, "_suptitle", None) is not None and fig._suptitle.get_text():
        texts.append((f"suptitle {fig._suptitle.get_text()!r}", fig._suptitle, None))
    out = []
    extents = [(name, t.get_window_extent(renderer)) for name, t, _ in texts]
    for (name, t, own), (_, e) in zip(texts, extents):
        if e.x0 < box.x0 - 0.5 or e.y0 < box.y0 - 0.5 or e.x1 > box.x1 + 0.5 or e.y1 > box.y1 + 0.5:
            out.append(f"{name} is cut by the figure's edge")
        for j, ax in enumerate(fig.axes):
            if ax is own:
                continue
            if e.overlaps(ax.get_window_extent(renderer)):
                out.append(f"{name} overlaps axes {j} ({ax.get_label() or 'unnamed'})")
        for other, oe in extents:
            if other != name and e.overlaps(oe):
                out.append(f"{name} overlaps {other}")
    return out


def _method_style(name: str) -> dict:
    # One colour per model; its SGV re-ranking dashed in the same colour.
    base = name[:-4] if name.endswith("_sgv") else name
    colours = {"scancontext": "tab:gray", "source_only": "tab:blue", "geoadapt": "tab:red", "supervised": "tab:green"}
    return {"color": colours.get(base), "ls": "--" if name.endswith("_sgv") else "-"}


def distance_histograms_figure(pos_before, neg_before, pos_after, neg_after, *, bins: int = 50,
                               title: str = "L2 distance of global descriptors"):
    """The figure of ``plot_distance_histograms`` (not saved)."""
    fig, axes = _figure(2)
    arrays = [np.asarray(a, np.float64).ravel() for a in (pos_before, neg_before, pos_after, neg_after)]
    hi = max([a.max() for a in arrays if a.size] + [1e-6])
    edges = np.linspace(0.0, hi, bins + 1)
    for ax, (p, n), name in zip(axes, ((arrays[0], arrays[1]), (arrays[2], arrays[3])),
                                ("before adaptation", "after adaptation")):
        ax.hist(n, bins=edges, alpha=0.6, density=True, color="tab:red", label=f"negative pairs ({n.size})")
        ax.hist(p, bins=edges, alpha=0.6, density=True, color="tab:blue", label=f"positive pairs ({p.size})")
        ax.set_title(name)
        ax.set_xlabel("L2 distance")
        ax.set_ylabel("density")
        ax.legend()
    fig.suptitle(title)
    return fig


def plot_distance_histograms(pos_before, neg_before, pos_after, neg_after, path, *, bins: int = 50,
                             title: str = "L2 distance of global descriptors") -> pathlib.Path:
    """Fig. 2: histograms of descriptor distances of positive and negative pairs.

    Args:
      pos_before, neg_before: [P], [M] float, distances of ground-truth positive / negative
        pairs with the source-only model; pos_after, neg_after: the same after adaptation.
      path: PNG to write.
    """
    return _save(distance_histograms_figure(pos_before, neg_before, pos_after, neg_after, bins=bins, title=title), path)


def pseudo_label_figure(positives, negatives=None, *, t_pos: float = 3.0, t_neg: float = 20.0, bins: int = 50):
    """The figure of ``plot_pseudo_label_distances`` (not saved)."""
    p = np.asarray(positives, np.float64).ravel()
    n = None if negatives is None else np.asarray(negatives, np.float64).ravel()
    if n is None:
        fig, (ax,) = _figure(1)
        ax.hist(p, bins=bins, color="tab:green")
        ax.axvline(t_pos, color="k", ls="--", label=f"T_pos = {t_pos:g} m")
        frac = float((p <= t_pos).mean()) if p.size else float("nan")
        ax.set_title(_wrap(f"pseudo-label positives: {p.size} pairs, {100 * frac:.1f}% within T_pos"))
        ax.set_xlabel("ground-truth distance between the clouds (m)")
        ax.set_ylabel("pairs")
        ax.legend()
        return fig
    fig, (ax, bx) = _figure(2, width=5.5)
    hi = max([a.max() for a in (p, n) if a.size] + [t_neg * 1.5])
    edges = np.linspace(0.0, hi, bins + 1)
    ax.hist(n, bins=edges, alpha=0.6, color="tab:red", label=f"pseudo-negatives ({n.size})")
    ax.hist(p, bins=edges, alpha=0.6, color="tab:blue", label=f"pseudo-positives ({p.size})")
    ax.set_yscale("log")
    ax.set_xlabel("ground-truth distance between the clouds (m)")
    ax.set_ylabel("pairs (log scale)")
    ax.set_title("ground-truth distances of the pseudo-labels")
    # Precision as a function of the distance threshold: a positive is correct within d, a
    # negative beyond d; at d = T_pos and T_neg these are the report's two precisions.
    d = np.linspace(0.0, hi, 400)
    prec_p = np.searchsorted(np.sort(p), d, side="right") / max(p.size, 1) if p.size else np.full(d.shape, np.nan)
    prec_n = 1.0 - np.searchsorted(np.sort(n), d, side="left") / max(n.size, 1) if n.size else np.full(d.shape, np.nan)
    bx.plot(d, 100 * prec_p, color="tab:blue", label="positives within d")
    bx.plot(d, 100 * prec_n, color="tab:red", label="negatives beyond d")
    at_p = 100 * float((p <= t_pos).mean()) if p.size else float("nan")
    at_n = 100 * float((n >= t_neg).mean()) if n.size else float("nan")
    for a in (ax, bx):
        a.axvline(t_pos, color="tab:blue", ls=":", lw=1)
        a.axvline(t_neg, color="tab:red", ls=":", lw=1)
    bx.plot([t_pos], [at_p], "o", color="tab:blue")
    bx.plot([t_neg], [at_n], "o", color="tab:red")
    bx.set_ylim(0, 102)
    bx.set_xlabel("distance threshold d (m)")
    bx.set_ylabel("precision (%)")
    bx.set_title(_wrap(f"{at_p:.1f}% of positives within {t_pos:g} m, {at_n:.1f}% of negatives beyond {t_neg:g} m"))
    ax.legend(fontsize=8)
    bx.legend(fontsize=8, loc="center right")
    return fig


def plot_pseudo_label_distances(distances, path, *, t_pos: float = 3.0, bins: int = 50, negatives=None,
                                t_neg: float = 20.0) -> pathlib.Path:
    """Fig. 3: ground-truth distances (metres) of the pseudo-labelled pairs.

    Args:
      distances: [P] float, metres between anchor and positive for every pseudo-label positive.
      t_pos: the ground-truth positive threshold, drawn as a line for reference.
      negatives: optional [M] float, metres between anchor and each (scored) pseudo-negative;
        with it a second panel shows the precision against the distance threshold d: the
        share of positives within d and of negatives beyond d (at T_pos / T_neg the report's
        positive / negative precision).
      t_neg: the ground-truth negative threshold.
    """
    return _save(pseudo_label_figure(distances, negatives, t_pos=t_pos, t_neg=t_neg, bins=bins), path)


def precision_recall_figure(curves: dict, *, title: str = "precision-recall"):
    """The figure of ``plot_precision_recall`` (not saved)."""
    fig, (ax,) = _figure(1, width=5.5, height=4.5)
    names = [m for m in METHODS if m in curves] + [m for m in curves if m not in METHODS]
    for label in names:
        c = curves[label]
        p, r = (c.precision, c.recall) if hasattr(c, "precision") else c
        ax.plot(np.asarray(r), np.asarray(p), label=METHOD_NAMES.get(label, label), **_method_style(label))
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.03)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(_wrap(title))
    # Below the axes: inside, it hides whichever curve runs under it.
    fig.legend(loc="outside lower center", ncol=2, fontsize=8)
    return fig


def plot_precision_recall(curves: dict, path, *, title: str = "precision-recall") -> pathlib.Path:
    """Fig. 4: precision-recall curves, one per method, in one plot.

    Args:
      curves: {label: (precision [T], recall [T])} or {label: PRCurve}; a label among
        ``METHODS`` is drawn under its ``METHOD_NAMES`` name, in ``METHODS`` order, SGV
        re-rankings dashed in their model's colour.
    """
    return _save(precision_recall_figure(curves, title=title), path)


def correspondences_figure(pairs: dict, *, max_lines: int = 300, gap: float = 10.0):
    """The figure of ``plot_correspondences`` (not saved)."""
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection

    fig, axes = _figure(max(len(pairs), 1), width=6.0, height=4.8)
    cmap = colormaps["viridis"]
    for ax, (title, p) in zip(axes, pairs.items()):
        xa, xb = np.asarray(p["xyz_a"], np.float64), np.asarray(p["xyz_b"], np.float64)
        ca, cb = np.asarray(p["corr_a"], np.float64), np.asarray(p["corr_b"], np.float64)
        w = np.asarray(p["inlier"], np.float64).ravel()
        w = w / w.max() if w.size and w.max() > 0 else w
        shift = np.array([xa[:, 0].max() - xb[:, 0].min() + gap, 0.0]) if xa.size and xb.size else np.zeros(2)
        ax.scatter(xa[:, 0], xa[:, 1], s=0.5, c="0.6")
        ax.scatter(xb[:, 0] + shift[0], xb[:, 1] + shift[1], s=0.5, c="0.6")
        order = np.argsort(w)[-max_lines:]  # most confident drawn last, on top
        segs = np.stack([ca[order, :2], cb[order, :2] + shift], axis=1)
        lc = LineCollection(segs, colors=cmap(w[order]), linewidths=0.8)
        ax.add_collection(lc)
        # Equal scales by the data limits, not by shrinking the panel: a shrunk panel left its
        # centred title hanging over the figure's edge.
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(_wrap(f"{title}, {w.size} correspondences", 44))
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    sm = ScalarMappable(cmap=cmap)
    sm.set_clim(0, 1)
    # One colorbar for every panel, below them: beside a panel it took the room of its title.
    fig.colorbar(sm, ax=axes, location="bottom", shrink=0.5, aspect=40,
                 label="inlier probability (eigenvector / its maximum)")
    return fig


def plot_correspondences(pairs: dict, path, *, max_lines: int = 300, gap: float = 10.0) -> pathlib.Path:
    """Pairs seen from above with correspondences coloured by inlier probability.

    Args:
      pairs: {title: {"xyz_a": [Na, 3], "xyz_b": [Nb, 3] clouds (metres, own frames),
        "corr_a": [M, 3], "corr_b": [M, 3] corresponding points, "inlier": [M] float
        eigenvector value (any scale; normalised by its maximum)}}, e.g. one positive and one
        negative pair. Cloud b is drawn to the right of cloud a; one colorbar below the panels.
      max_lines: at most this many correspondences drawn (the most confident).
      gap: metres between the two clouds in the drawing.
    """
    return _save(correspondences_figure(pairs, max_lines=max_lines, gap=gap), path)


def paper_comparison_figure(methods: dict, shift: str | None, *, target: str = "target"):
    """The figure of ``plot_paper_comparison`` (not saved)."""
    names = [m for m in METHODS if m in methods]
    paper = PAPER_RESULTS.get(shift, {})
    fig, (ax,) = _figure(1, width=7.0, height=4.2)
    x = np.arange(len(names))
    ours = [float(methods[m]["R@1"]) if methods[m].get("R@1") is not None else np.nan for m in names]
    width = 0.4 if paper else 0.6
    bars = ax.bar(x - (width / 2 if paper else 0.0), ours, width=width, color="tab:blue", label="this run")
    ax.bar_label(bars, fmt="%.1f", fontsize=7)
    if paper:
        theirs = [paper[m][1][0] if m in paper else np.nan for m in names]
        pb = ax.bar(x + width / 2, theirs, width=width, color="tab:orange",
                    label=f"paper, {PAPER_SOURCE[shift]}")
        ax.bar_label(pb, labels=[f"{v:.1f}" if np.isfinite(v) else "" for v in theirs], fontsize=7)
    ax.set_xticks(x)
    ax.set_xticklabels([_wrap(METHOD_NAMES[m], 14) for m in names], fontsize=8)
    ax.set_ylabel("R@1 (%)")
    ax.set_ylim(0, 108)
    where = f"{shift} shift" if paper else "no paper numbers for this kind of target"
    ax.set_title(_wrap(f"R@1 on {target} beside the paper ({where})", 70))
    fig.legend(loc="outside lower center", ncol=2, fontsize=8)  # never over a bar
    return fig


def plot_paper_comparison(methods: dict, shift: str | None, path, *, target: str = "target") -> pathlib.Path:
    """Each method's R@1 as a bar beside the paper's for the same kind of shift.

    Args:
      methods: results["methods"] ({name: {"R@1", ...}}, percent).
      shift: "moderate" (paper Table II averages) or "severe" (Table III averages), see
        ``paper_shift``; None draws this run's bars only.
      target: the target's name, for the title.
    """
    return _save(paper_comparison_figure(methods, shift, target=target), path)


def ablation_figure(rows):
    """The figure of ``plot_ablation`` (not saved)."""
    fig, (ax,) = _figure(1, width=6.0)
    labels = [f"scale {'✓' if r['scaling'] else '-'} / sort {'✓' if r['sorting'] else '-'}" for r in rows]
    x = np.arange(len(rows))
    for i, k in enumerate(METRICS):
        ax.bar(x + (i - 1) * 0.27, [r[k] for r in rows], width=0.27, label=k)
    ax.set_xticks(x)
    ax.set_xticklabels(labels, fontsize=8)
    ax.set_ylabel("recall (%)")
    ax.set_title("GCC input: scaling and sorting (Table IV)")
    ax.legend()
    return fig


def plot_ablation(rows, path) -> pathlib.Path:
    """Table IV as grouped bars.

    Args:
      rows: list of {"scaling": bool, "sorting": bool, "R@1", "R@5", "R@1%"}.
    """
    return _save(ablation_figure(rows), path)


def _plots_from_extras(extras: dict, plots: pathlib.Path, results: dict | None = None) -> list[pathlib.Path]:
    made = []
    h = extras.get("histograms")
    if h:
        made.append(plot_distance_histograms(*h["before"], *h["after"], plots / "l2_distance_histograms.png"))
    if extras.get("pseudo_label_distances") is not None:
        made.append(plot_pseudo_label_distances(extras["pseudo_label_distances"], plots / "pseudo_label_distances.png",
                                                t_pos=extras.get("t_pos", 3.0), t_neg=extras.get("t_neg", 20.0),
                                                negatives=extras.get("pseudo_negative_distances")))
    if extras.get("pr_curves"):
        made.append(plot_precision_recall(extras["pr_curves"], plots / "precision_recall.png",
                                          title="precision-recall of the top-1 retrieval"))
    if extras.get("pairs"):
        made.append(plot_correspondences(extras["pairs"], plots / "correspondences.png"))
    if extras.get("ablation"):
        made.append(plot_ablation(extras["ablation"], plots / "ablation_sort_scale.png"))
    if results and results.get("methods"):
        made.append(plot_paper_comparison(results["methods"], extras.get("shift"), plots / "recall_vs_paper.png",
                                          target=results.get("target", "target")))
    return made


def write_report(workdir, results: dict, extras: dict | None = None) -> dict:
    """Write results.json, report.md and the plots of one run.

    Args:
      workdir: the run's folder.
      results: {"experiment", "source", "target", "methods": {NAME: {"R@1", "R@5", "R@1%"}},
        "pseudo_labels": statistics dict or None, "timings_s": {stage: seconds}} (NAME among
        ``METHODS``; recalls in percent).
      extras: optional {"protocol": str, "notes": str, "histograms": {"before": (pos, neg),
        "after": (pos, neg)}, "pseudo_label_distances": [P], "pseudo_negative_distances": [M],
        "t_pos": float, "t_neg": float, "pr_curves": {label: (precision, recall)},
        "pairs": {title: {...}} (see ``plot_correspondences``), "ablation": [rows] (see
        ``plot_ablation``), "shift": "moderate" | "severe" | None (``paper_shift``)}.

    Returns:
      {"results": path, "report": path, "plots": [paths]}.
    """
    extras = dict(extras or {})
    workdir = pathlib.Path(workdir)
    clean = validate_results(results)
    res_path = workdir / "results.json"
    plots = workdir / "plots"
    made = _plots_from_extras(extras, plots, clean)
    # Link every plot in the folder (also those a runner drew itself).
    pngs = sorted(set(made) | set(plots.glob("*.png"))) if plots.is_dir() else []

    lines = [f"# {clean['experiment']}: {clean['source']} → {clean['target']}", "",
             f"## Place recognition on {clean['target']} (trained on {clean['source']})", "",
             results_table(clean), ""]
    lines += ["Recall in percent.", ""]
    shift = extras.get("shift")
    if shift in PAPER_RESULTS:
        lines += [f"## Beside the paper ({shift} shift)", "",
                  f"The paper's numbers: {PAPER_SOURCE[shift]} (Knights et al., RA-L 2023), over its real "
                  f"{'Wild-Places' if shift == 'severe' else 'ALITA / NCLT'} targets; this run's target is "
                  f"{clean['target']}.", "", paper_table(clean["methods"], shift), ""]
    pseudo = clean.get("pseudo_labels")
    if pseudo:
        lines += ["## Pseudo-labels", "", "| anchors | positives | negatives | excluded anchors |"
                  " positive precision | negative precision |", "|---:|---:|---:|---:|---:|---:|"]
        prec = [("-" if pseudo[k] is None else f"{100 * pseudo[k]:.2f}%") for k in PSEUDO_KEYS[4:]]
        lines += [f"| {pseudo['anchors']} | {pseudo['positives']} | {pseudo['negatives']} |"
                  f" {pseudo['excluded_anchors']} | {prec[0]} | {prec[1]} |", "",
                  "Precisions against ground truth (diagnostic only, never used for training); '-' where"
                  " the target has no ground truth.", ""]
    if extras.get("ablation"):
        lines += ["## Ablation: scaling and sorting of the inlier profile", "", "| Scaling | Sorting | R@1 | R@5 | R@1% |",
                  "|:-:|:-:|---:|---:|---:|"]
        for r in extras["ablation"]:
            lines.append(f"| {'✓' if r['scaling'] else '-'} | {'✓' if r['sorting'] else '-'} | {_fmt(r['R@1'])} |"
                         f" {_fmt(r['R@5'])} | {_fmt(r['R@1%'])} |")
        lines.append("")
    timings = clean.get("timings_s") or {}
    if timings:
        lines += ["## Timings", "", "| stage | seconds |", "|---|---:|"]
        lines += [f"| {k} | {_fmt(v)} |" for k, v in timings.items()]
        lines += [f"| total | {_fmt(sum(v for v in timings.values() if v is not None))} |", ""]
    lines += ["## Protocol", "", extras.get("protocol", DEFAULT_PROTOCOL), ""]
    if extras.get("notes"):
        lines += ["## Notes", "", extras["notes"], ""]
    if pngs:
        lines += ["## Plots", ""]
        lines += [f"![{p.stem}](plots/{p.name})" for p in pngs]
        lines.append("")
    rep_path = workdir / "report.md"
    _atomic_write_text(rep_path, "\n".join(lines))
    # results.json last: where it is new, the plots and report.md beside it are of the same run.
    _atomic_write_text(res_path, json.dumps(clean, indent=2, allow_nan=False) + "\n")
    return {"results": res_path, "report": rep_path, "plots": pngs}
