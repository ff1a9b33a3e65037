"""Writes benchmarks/RESULTS.md from the per-topic tables in benchmarks/results/*.md.

Each benchmark writes its table with the command that reproduces it into
benchmarks/results/<topic>.md (`--write`, `harness.write_table`), or its author pastes it there;
this joins them in a fixed order.

    .venv/bin/python -m benchmarks.assemble_results
"""

import pathlib

from geoadapt_jax import atomic

ORDER = ["voxel_pad", "data_loading", "synthetic", "revisit_changes", "train_throughput", "train_profile", "gcc_throughput", "gcc_floor",
         "pseudo_labels", "pseudo_label_scale", "distributed", "index_latency", "demo", "kitti_bev",
         "rehearsal"]
HEADER = """# Benchmark results

All numbers were measured on the project's 2-core CPU machine (no accelerator) unless a table
says otherwise. Each table states the command that reproduces it and compares against a
baseline measured in the same run, because timings on these machines are noisy; many were
taken while other jobs loaded the same two cores, which each table notes.

Regenerate this file with `python -m benchmarks.assemble_results`.
"""


def main():
    here = pathlib.Path(__file__).parent
    parts = {p.stem: p for p in (here / "results").glob("*.md")}
    names = [n for n in ORDER if n in parts] + sorted(set(parts) - set(ORDER))
    body = [HEADER]
    for n in names:
        body.append(parts[n].read_text().strip() + "\n")
    atomic.write_text(here / "RESULTS.md", "\n".join(body))


if __name__ == "__main__":
    main()
