"""Writes benchmarks/RESULTS.md from the per-topic tables in benchmarks/results/*.md.

Each benchmark writes its table with the command that reproduces it into
benchmarks/results/<topic>.md (`--write`, `harness.write_table`), or its author pastes it there;
this joins them in a fixed order.

    .venv/bin/python -m benchmarks.assemble_results [--out FILE]
"""

import argparse
import pathlib

from geoadapt_jax import atomic

ORDER = ["voxel_pad", "data_loading", "synthetic", "revisit_changes", "train_throughput", "train_profile", "train_allocator", "gcc_throughput", "gcc_floor",
         "pseudo_labels", "pseudo_label_scale", "distributed", "index_latency", "demo", "kitti_bev", "encoder",
         "rehearsal"]
HEADER = """# Benchmark results

All numbers were measured on the project's 2-core CPU machine (no accelerator) unless a table
says otherwise. Each table states the command that reproduces it and compares against a
baseline measured in the same run, because timings on these machines are noisy; many were
taken while other jobs loaded the same two cores, which each table notes.

Regenerate this file with `python -m benchmarks.assemble_results`.
"""


def assemble(results_dir) -> str:
    """RESULTS.md's text from the tables in ``results_dir`` (ORDER first, then the rest by name)."""
    parts = {p.stem: p for p in pathlib.Path(results_dir).glob("*.md")}
    names = [n for n in ORDER if n in parts] + sorted(set(parts) - set(ORDER))
    return "\n".join([HEADER] + [parts[n].read_text().strip() + "\n" for n in names])


def main(argv=None):
    here = pathlib.Path(__file__).parent
    ap = argparse.ArgumentParser(prog="python -m benchmarks.assemble_results", description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(here / "RESULTS.md"), help="where to write (default: benchmarks/RESULTS.md)")
    args = ap.parse_args(argv)
    atomic.write_text(args.out, assemble(here / "results"))


if __name__ == "__main__":
    main()
