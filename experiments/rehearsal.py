"""Rehearsal of the paper's eight experiments on simulated data in their datasets' own layouts.

Each real dataset is stood in for by a small simulated one that ``geoadapt_jax.data.synthetic``
writes in exactly that dataset's files and frames (KITTI and MulRan urban sources, an ALITA
urban target, an NCLT campus target, Wild-Places Venman / Karawatha forest targets, each with
its own sensor), and each config runs unchanged apart from the schedule lengths below, through
the same ``python -m experiments.run`` a user types, at the config's own model and
preprocessing (4,096 points). It proves that a user who owns the real data can run the paper's
experiments the first time; its recalls say nothing about the method (two short runs, two
training steps).

  python -m experiments.rehearsal                       # all eight, table at the end
  python -m experiments.rehearsal --configs mulran_to_wild:karawatha --out workdir/rehearsal

Writes ``<out>/<config>/`` (a normal workdir each), ``<data>/`` (the simulated datasets, kept
for the next run) and the table to ``--table`` (default benchmarks/results/rehearsal.md).
A config whose workdir is complete is not run again (its stage markers skip every stage).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import subprocess
import sys
import time

# Simulated stand-in of each dataset: world, sensor, layout, runs, scans per run, options.
DATASETS = {
    "kitti": dict(world="urban", sensor="hdl64", layout="kitti", runs=2, scans_per_run=60),
    "mulran": dict(world="urban", sensor="os1_64", layout="mulran", runs=2, scans_per_run=60),
    # ALITA: TRAIN/00, then DATABASE/val_5 and QUERY/val_5.
    "alita": dict(world="urban", sensor="vlp16", layout="alita", runs=3, scans_per_run=40),
    # NCLT: one training date, then the first two evaluation dates (database, queries).
    "nclt": dict(world="campus", sensor="hdl32", layout="nclt", runs=3, scans_per_run=40),
    "wild_venman": dict(world="forest", sensor="vlp16", layout="wild_places", runs=2, scans_per_run=60, env="Venman"),
    "wild_karawatha": dict(world="forest", sensor="vlp16", layout="wild_places", runs=2, scans_per_run=60,
                           env="Karawatha"),
}
# (config file, argument, source dataset, target dataset)
CONFIGS = (
    ("kitti_to_alita", None, "kitti", "alita"),
    ("kitti_to_nclt", None, "kitti", "nclt"),
    ("kitti_to_wild", "venman", "kitti", "wild_venman"),
    ("kitti_to_wild", "karawatha", "kitti", "wild_karawatha"),
    ("mulran_to_alita", None, "mulran", "alita"),
    ("mulran_to_nclt", None, "mulran", "nclt"),
    ("mulran_to_wild", "venman", "mulran", "wild_venman"),
    ("mulran_to_wild", "karawatha", "mulran", "wild_karawatha"),
)
# Schedule lengths only: everything else is the config as written (docs/datasets.md, "Rehearsal").
SCHEDULE = (
    "--config.pretrain.epochs=1", "--config.pretrain.steps_per_epoch=2",
    "--config.gcc.epochs=1", "--config.gcc.max_anchors=20",
    "--config.adapt.epochs=1", "--config.adapt.steps_per_epoch=2",
    "--config.pseudo.k=5",
)
STAGES = ("pretrain", "gcc", "pseudo_label", "adapt", "supervised", "evaluate")
REPO = pathlib.Path(__file__).resolve().parents[1]


def name_of(config: str, arg: str | None) -> str:
    return config + (f":{arg}" if arg else "")


def generate(kind: str, data_dir: pathlib.Path, seed: int = 0) -> pathlib.Path:
    """The simulated stand-in of dataset ``kind`` (written once, then reused); returns its root."""
    from geoadapt_jax.data.synthetic import generate_dataset

    spec = dict(DATASETS[kind])
    return generate_dataset(spec.pop("world"), spec.pop("sensor"), spec.pop("runs"), spec.pop("scans_per_run"),
                            seed, data_dir / kind, layout=spec.pop("layout"), env=spec.pop("env", None),
                            progress=False)


def command(config: str, arg: str | None, source: pathlib.Path, target: pathlib.Path, workdir: pathlib.Path,
            extra=()) -> list[str]:
    """The ``experiments.run`` command line of one rehearsal run."""
    spec = f"experiments/{config}.py" + (f":{arg}" if arg else "")
    return [sys.executable, "-m", "experiments.run", f"--config={spec}", f"--config.source.root={source}",
            f"--config.target.root={target}", *SCHEDULE, *extra, f"--workdir={workdir}"]


def run_one(config: str, arg: str | None, source_kind: str, target_kind: str, out: pathlib.Path,
            data_dir: pathlib.Path, extra=(), log=None) -> dict:
    """Generates (if needed) and runs one config; returns its row of the table."""
    t0 = time.perf_counter()
    src, tgt = generate(source_kind, data_dir), generate(target_kind, data_dir)
    t_data = time.perf_counter() - t0
    work = out / name_of(config, arg).replace(":", "_")
    argv = command(config, arg, src, tgt, work, extra)
    t1 = time.perf_counter()
    with open(work.with_suffix(".log") if log is None else log, "w") as f:
        proc = subprocess.run(argv, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - t1
    row = {"config": name_of(config, arg), "returncode": proc.returncode, "wall_s": wall, "data_s": t_data,
           "workdir": str(work), "command": " ".join(argv[1:])}
    res = work / "results.json"
    if proc.returncode == 0 and res.is_file():
        r = json.loads(res.read_text())
        row["protocol"] = r.get("protocol", {})
        row["stages_s"] = r.get("timings_s", {})
        row["methods"] = {m: v.get("R@1") for m, v in r["methods"].items()}
        row["pseudo_labels"] = r.get("pseudo_labels")
        row["plots"] = len(list((work / "plots").glob("*.png")))
    return row


METHOD_ORDER = ("source_only", "source_only_sgv", "geoadapt", "geoadapt_sgv", "supervised", "scancontext")


def _fmt(v, digits=1):
    return "-" if v is None else f"{v:.{digits}f}"


def table(rows) -> str:
    """Markdown table: config, wall time, stage times, R@1 of every method."""
    head = ["config", "protocol (queries)", "wall (s)", *[f"{s} (s)" for s in STAGES],
            *["R@1 " + m.replace("_", " ") for m in METHOD_ORDER]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r["returncode"] != 0 or "methods" not in r:
            lines.append(f"| {r['config']} | FAILED (exit {r['returncode']}, see {r['workdir']}.log) |"
                         + " |" * (len(head) - 2))
            continue
        p = r["protocol"]
        cells = [r["config"], f"{p.get('kind', '?').replace('_sequence', '')} ({p.get('queries', '?')})",
                 _fmt(r["wall_s"], 0), *[_fmt(r["stages_s"].get(s), 0) for s in STAGES],
                 *[_fmt(r["methods"].get(m), 2) for m in METHOD_ORDER]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_table(path: pathlib.Path, rows, argv) -> None:
    text = "\n".join([
        "# Rehearsal: the paper's eight configs on simulated data in their datasets' layouts", "",
        f"Reproduce: `{' '.join(argv)}` (or `make rehearsal`). Machine: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cores. Schedules: {' '.join(SCHEDULE)}; everything else as the config is written "
        "(4,096 points, the paper-scale encoder). The recalls measure nothing about the method (two training steps); "
        "they show that every stage ran and every method was evaluated on the target's own protocol.", "",
        "Datasets: " + "; ".join(f"{k}: {v['world']} {v['sensor']}, {v['layout']} layout, {v['runs']} x "
                                 f"{v['scans_per_run']} scans" for k, v in DATASETS.items()) + ".", "",
        table(rows), "",
        "adapt '-': the stage was skipped with a note in the report, because with two training steps the GCC is "
        "uncalibrated (betas near 0.5) and no candidate reaches alpha_pos = 0.95; GeoAdapt then equals the source "
        "model. tests/test_rehearsal.py also runs the adaptation stage on every layout (a second pass with thresholds inside the uncalibrated GCC's band). Venman and "
        "Karawatha stand-ins are the same simulated forest under the two environments' names, so their rows agree.",
        "",
        f"Load average while the table was written: {', '.join(f'{x:.1f}' for x in os.getloadavg())} "
        "(1, 5, 15 min); times are wall clock of each `experiments.run` process, data generation excluded.", "",
    ])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.rehearsal", description=__doc__.split("\n")[0])
    p.add_argument("--configs", default=",".join(name_of(c, a) for c, a, _, _ in CONFIGS),
                   help="comma-separated config[:arg] names (default: all eight)")
    p.add_argument("--out", default="workdir/rehearsal", help="one workdir per config below it")
    p.add_argument("--data", default="data/rehearsal", help="the simulated datasets (generated once)")
    p.add_argument("--table", default="benchmarks/results/rehearsal.md", help="where the table is written")
    a = p.parse_args(argv)
    want = [s.strip() for s in a.configs.split(",") if s.strip()]
    known = {name_of(c, x): (c, x, s, t) for c, x, s, t in CONFIGS}
    unknown = [w for w in want if w not in known]
    if unknown:
        p.error(f"unknown configs {unknown}; known: {sorted(known)}")
    out, data_dir = pathlib.Path(a.out).resolve(), pathlib.Path(a.data).resolve()
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, w in enumerate(want):
        print(f"[rehearsal] {i + 1}/{len(want)} {w} ...", flush=True)
        row = run_one(*known[w], out, data_dir)
        rows.append(row)
        ok = "ok" if row["returncode"] == 0 and "methods" in row else f"FAILED (exit {row['returncode']})"
        print(f"[rehearsal] {w}: {ok} in {row['wall_s']:.0f} s", flush=True)
    print(table(rows), flush=True)
    write_table(pathlib.Path(a.table), rows, ["python", "-m", "experiments.rehearsal", *(argv or sys.argv[1:])])
    return 0 if all(r["returncode"] == 0 and "methods" in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
