"""The one table of benchmarks/device_check.sh, from the files its steps left in OUT_DIR.

    .venv/bin/python -m benchmarks.device_check_table OUT_DIR MODE

Reads OUT_DIR/steps.tsv (step, exit status, start and end epoch seconds, limit), each step's
log (OUT_DIR/<step>.log) for its headline number, and OUT_DIR/<step>.peaks (one JSON line per
process: peak bytes and where they were measured) for the step's peak device memory.
"""

from __future__ import annotations

import ast
import json
import os
import re
import sys


def _dicts(text):
    """The Python dict reprs the benchmarks print, one a line."""
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line.startswith("{") and line.endswith("}"):
            try:
                out.append(ast.literal_eval(line))
            except (ValueError, SyntaxError):
                continue
    return out


def headline(step: str, log: str, out_dir: str) -> str:
    """The number a step is run for, read from its log ('' when the log has none)."""
    if step == "tests":
        m = re.findall(r"^=*\s*(\d+ (?:passed|failed).*?)(?: in [\d.]+s.*)?\s*=*$", log, re.M)
        return m[-1].strip() if m else ""
    if step == "gcc":
        rows = [d for d in _dicts(log) if "query_pairs_s" in d]
        return "; ".join(f"N={d['N']}: {d['query_pairs_s']:,.0f} pairs/s per query" for d in rows)
    if step == "train":
        rows = [d for d in _dicts(log) if "train_clouds_s" in d]
        return "; ".join(f"{d['points']} points: train {d['train_clouds_s']:.1f} clouds/s, forward "
                         f"{d['forward_clouds_s']:.1f} clouds/s ({d.get('backend', '?')})" for d in rows)
    if step == "pseudo":
        m = re.findall(r"^pairs_per_s=\S+ peak_rss_mib=\S+ exponent=\S+$", log, re.M)
        return m[-1] if m else ""
    if step == "stages":
        ok = os.path.isfile(os.path.join(out_dir, "stages_workdir", "results.json"))
        return "every stage ran, results.json written" if ok else ""
    return ""


def peak(path: str) -> str:
    """Largest peak over the processes of a step, in MiB, with where it was measured."""
    best, kind = 0, ""
    if os.path.isfile(path):
        with open(path, encoding="utf-8") as f:
            for line in f:
                try:
                    r = json.loads(line)
                except ValueError:
                    continue
                if r["peak_bytes"] > best:
                    best, kind = r["peak_bytes"], r["kind"]
    return f"{best / 2**20:,.0f} ({kind})" if best else "n/a"


def table(out_dir: str, mode: str) -> str:
    lines = [f"device check ({mode})", "",
             "| step | status | wall s (limit) | result | peak device memory MiB |", "|---|---|---|---|---|"]
    with open(os.path.join(out_dir, "steps.tsv"), encoding="utf-8") as f:
        for row in f:
            step, rc, start, end, limit = row.rstrip("\n").split("\t")
            rc = int(rc)
            status = "ok" if rc == 0 else ("timed out" if rc in (124, 137) else f"failed (exit {rc})")
            log_path = os.path.join(out_dir, f"{step}.log")
            log = open(log_path, encoding="utf-8", errors="replace").read() if os.path.isfile(log_path) else ""
            lines.append(f"| {step} | {status} | {float(end) - float(start):.0f} ({limit}) | "
                         f"{headline(step, log, out_dir) or '-'} | {peak(os.path.join(out_dir, step + '.peaks'))} |")
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) != 3:
        raise SystemExit("usage: python -m benchmarks.device_check_table OUT_DIR MODE")
    print(table(sys.argv[1], sys.argv[2]))
