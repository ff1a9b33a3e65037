"""What a run leaves for people to read: results.json, report.md and plots/*.png.

``write_report(workdir, results, extras)`` writes ``results.json`` (schema in the design's
ARCHITECTURE.md) and ``report.md``: a table laid out like the paper's
Tables II / III (rows = methods, R@1 / R@5 / R@1% per SOURCE->TARGET; with several runs an
Average column), the pseudo-label statistics, the timings and the evaluation protocol. Plots
are drawn from ``extras`` with the ``plot_*`` functions, which take plain arrays so a runner can
also call them directly:

* ``plot_distance_histograms``: L2 distances of positive / negative pairs before and after
  adaptation (paper Fig. 2);
* ``plot_pseudo_label_distances``: ground-truth distances of the pseudo-label positives (Fig. 3);
* ``plot_precision_recall``: precision-recall curves, e.g. source-only, GeoAdapt, supervised
  (Fig. 4);
* ``plot_correspondences``: pairs seen from above with their correspondences coloured by inlier
  probability (leading-eigenvector value);
* ``plot_ablation``: the sorting / scaling ablation (Table IV) as grouped bars.

Every file is written atomically (``geoadapt_jax.atomic``), plots and report.md first and
results.json last. Matplotlib is used through ``matplotlib.figure.Figure`` (Agg canvas), never
pyplot, so no global backend state is touched. Nothing here computes a metric.
"""

from __future__ import annotations

import json
import math
import pathlib

import numpy as np

__all__ = [
    "METHODS",
    "METHOD_NAMES",
    "plot_ablation",
    "plot_correspondences",
    "plot_distance_histograms",
    "plot_precision_recall",
    "plot_pseudo_label_distances",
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


def results_table(runs) -> str:
    """Markdown table in the layout of the paper's Tables II / III.

    Args:
      runs: a results dict or a list of them (one per SOURCE->TARGET); rows are the methods
        present in any run (in the order of ``METHODS``); with several runs an Average column
        (mean over the runs that report the method) is added. The best value of each column is
        in bold.
    """
    runs = [runs] if isinstance(runs, dict) else list(runs)
    methods = [m for m in METHODS if any(m in r["methods"] for r in runs)]
    groups = [f"{r['source']}→{r['target']}" for r in runs]
    cols = [[(r["methods"].get(m) or {}).get(k) for m in methods] for r in runs for k in METRICS]
    if len(runs) > 1:
        groups.append("Average")
        for k in METRICS:
            col = []
            for m in methods:
                vals = [r["methods"][m][k] for r in runs if m in r["methods"] and r["methods"][m].get(k) is not None]
                col.append(float(np.mean(vals)) if vals else None)
            cols.append(col)
    best = []
    for col in cols:
        vals = [v for v in col if v is not None and math.isfinite(v)]
        best.append(max(vals) if vals else None)
    head = "| Method | " + " | ".join(f"{g} {k}" for g in groups for k in METRICS) + " |"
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


def _figure(ncols=1, width=5.0, height=4.0):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width * ncols, height), dpi=100)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _save(fig, path) -> pathlib.Path:
    import io as _io

    from geoadapt_jax import atomic, faults

    path = pathlib.Path(path)
    fig.tight_layout()
    buf = _io.BytesIO()
    fig.savefig(buf, format=path.suffix.lstrip(".").lower() or "png")
    atomic.write_bytes(path, buf.getvalue())  # a killed run never leaves half a PNG under its name
    faults.point(f"report-plot:{path.name}")
    return path


def plot_distance_histograms(pos_before, neg_before, pos_after, neg_after, path, *, bins: int = 50,
                             title: str = "L2 distance of global descriptors") -> pathlib.Path:
    """Fig. 2: histograms of descriptor distances of positive and negative pairs.

    Args:
      pos_before, neg_before: [P], [M] float, distances of ground-truth positive / negative
        pairs with the source-only model; pos_after, neg_after: the same after adaptation.
      path: PNG to write.
    """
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
    return _save(fig, path)


def plot_pseudo_label_distances(distances, path, *, t_pos: float = 3.0, bins: int = 50) -> pathlib.Path:
    """Fig. 3: ground-truth distances (metres) of the pseudo-label positive pairs.

    Args:
      distances: [P] float, metres between anchor and positive for every pseudo-label positive.
      t_pos: the ground-truth positive threshold, drawn as a line for reference.
    """
    d = np.asarray(distances, np.float64).ravel()
    fig, (ax,) = _figure(1)
    ax.hist(d, bins=bins, color="tab:green")
    ax.axvline(t_pos, color="k", ls="--", label=f"T_pos = {t_pos:g} m")
    frac = float((d <= t_pos).mean()) if d.size else float("nan")
    ax.set_title(f"pseudo-label positives: {d.size} pairs, {100 * frac:.1f}% within T_pos")
    ax.set_xlabel("ground-truth distance between the clouds (m)")
    ax.set_ylabel("pairs")
    ax.legend()
    return _save(fig, path)


def plot_precision_recall(curves: dict, path, *, title: str = "precision-recall") -> pathlib.Path:
    """Fig. 4: precision-recall curves.

    Args:
      curves: {label: (precision [T], recall [T])} or {label: PRCurve}.
    """
    fig, (ax,) = _figure(1)
    for label, c in curves.items():
        p, r = (c.precision, c.recall) if hasattr(c, "precision") else c
        ax.plot(np.asarray(r), np.asarray(p), label=label)
    ax.set_xlim(0, 1.02)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.set_title(title)
    ax.legend(loc="lower left")
    return _save(fig, path)


def plot_correspondences(pairs: dict, path, *, max_lines: int = 300, gap: float = 10.0) -> pathlib.Path:
    """Pairs seen from above with correspondences coloured by inlier probability.

    Args:
      pairs: {title: {"xyz_a": [Na, 3], "xyz_b": [Nb, 3] clouds (metres, own frames),
        "corr_a": [M, 3], "corr_b": [M, 3] corresponding points, "inlier": [M] float
        eigenvector value (any scale; normalised by its maximum)}}, e.g. one positive and one
        negative pair. Cloud b is drawn to the right of cloud a.
      max_lines: at most this many correspondences drawn (the most confident).
      gap: metres between the two clouds in the drawing.
    """
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.collections import LineCollection

    fig, axes = _figure(len(pairs), width=6.0, height=4.5)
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
        ax.set_aspect("equal")
        ax.set_title(f"{title} ({w.size} correspondences)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        sm = ScalarMappable(cmap=cmap)
        sm.set_clim(0, 1)
        fig.colorbar(sm, ax=ax, label="inlier probability (scaled eigenvector)")
    return _save(fig, path)


def plot_ablation(rows, path) -> pathlib.Path:
    """Table IV as grouped bars.

    Args:
      rows: list of {"scaling": bool, "sorting": bool, "R@1", "R@5", "R@1%"}.
    """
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
    return _save(fig, path)


def _plots_from_extras(extras: dict, plots: pathlib.Path) -> list[pathlib.Path]:
    made = []
    h = extras.get("histograms")
    if h:
        made.append(plot_distance_histograms(*h["before"], *h["after"], plots / "l2_distance_histograms.png"))
    if extras.get("pseudo_label_distances") is not None:
        made.append(plot_pseudo_label_distances(extras["pseudo_label_distances"], plots / "pseudo_label_distances.png",
                                                t_pos=extras.get("t_pos", 3.0)))
    if extras.get("pr_curves"):
        made.append(plot_precision_recall(extras["pr_curves"], plots / "precision_recall.png"))
    if extras.get("pairs"):
        made.append(plot_correspondences(extras["pairs"], plots / "correspondences.png"))
    if extras.get("ablation"):
        made.append(plot_ablation(extras["ablation"], plots / "ablation_sort_scale.png"))
    return made


def write_report(workdir, results: dict, extras: dict | None = None) -> dict:
    """Write results.json, report.md and the plots of one run.

    Args:
      workdir: the run's folder.
      results: {"experiment", "source", "target", "methods": {NAME: {"R@1", "R@5", "R@1%"}},
        "pseudo_labels": statistics dict or None, "timings_s": {stage: seconds}} (NAME among
        ``METHODS``; recalls in percent).
      extras: optional {"protocol": str, "notes": str, "histograms": {"before": (pos, neg),
        "after": (pos, neg)}, "pseudo_label_distances": [P], "t_pos": float,
        "pr_curves": {label: (precision, recall)}, "pairs": {title: {...}} (see
        ``plot_correspondences``), "ablation": [rows] (see ``plot_ablation``)}.

    Returns:
      {"results": path, "report": path, "plots": [paths]}.
    """
    extras = dict(extras or {})
    workdir = pathlib.Path(workdir)
    clean = validate_results(results)
    res_path = workdir / "results.json"
    plots = workdir / "plots"
    made = _plots_from_extras(extras, plots)
    # Link every plot in the folder (also those a runner drew itself).
    pngs = sorted(set(made) | set(plots.glob("*.png"))) if plots.is_dir() else []

    lines = [f"# {clean['experiment']}: {clean['source']} → {clean['target']}", "",
             "## Place recognition", "", results_table(clean), ""]
    lines += ["Recall in percent.", ""]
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
