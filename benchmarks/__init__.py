"""The project's benchmarks, one module per topic, each run from the repository root as

    .venv/bin/python -m benchmarks.<topic> <measurement> [options]     # e.g. benchmarks.gcc throughput

`benchmarks.harness` holds what they share (timers, peak memory, one process per setting, the
tables they write into benchmarks/results/<topic>.md). They use only the library's public API and
`geoadapt_jax.testing` (its references and the switches to the routes measured against), never a
private name (tests/test_architecture.py). `python -m benchmarks.assemble_results` joins the
recorded tables into benchmarks/RESULTS.md.

Run from the repository root: `python -m` puts the current folder first on the module search path, ahead of an unrelated
top-level `benchmarks` package that some installed distributions (dash) ship.
"""
