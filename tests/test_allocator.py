"""geoadapt_jax.allocator: a jitted call's buffers are not faulted in again on every call (measured
in fresh processes, with the system allocator as the failing control), and bad settings."""

import json
import os
import subprocess
import sys

import pytest

from _paths import REPO_ROOT
from geoadapt_jax import allocator

# A jitted call whose 64 MiB output is freed before the next call: with glibc's defaults every
# call maps it afresh and touches its 16,384 pages again. The median over ten calls, after
# fifteen in which the tuned heap settles.
PROBE = r"""
import json, resource, sys
from geoadapt_jax.allocator import tune_allocator
applied = tune_allocator()
import jax, jax.numpy as jnp, numpy as np
f = jax.jit(lambda x: x * 2.0 + 1.0)
x = jnp.ones((16 * 2**20,), jnp.float32)
for _ in range(15):  # the heap settles in the first few calls (the frees come asynchronously)
    f(x).block_until_ready()
faults = []
for _ in range(10):
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    y = f(x).block_until_ready()
    del y
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - r0)
print(json.dumps({"applied": applied, "faults_per_call": float(np.median(faults)), "check": float(f(x)[123])}))
"""


def _probe(mode):
    env = {**os.environ, allocator.ENV_VAR: mode, "JAX_PLATFORMS": "cpu"}
    env.pop("XLA_FLAGS", None)
    out = subprocess.run([sys.executable, "-c", PROBE], env=env, cwd=REPO_ROOT, capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(allocator._libc() is None, reason="needs glibc (mallopt)")
def test_tuned_allocator_keeps_buffers_mapped_control_system_allocator():
    tuned, system = _probe("tuned"), _probe("system")
    assert tuned["applied"] == allocator.SETTINGS and system["applied"] is None
    assert tuned["check"] == system["check"] == 3.0  # same results
    # The control faults in (nearly) every page of the 64 MiB output on every call ...
    assert system["faults_per_call"] > 0.5 * 16 * 2**20 * 4 / 4096
    # ... the tuned process reuses the memory it freed.
    assert tuned["faults_per_call"] < 0.1 * system["faults_per_call"]


def test_bad_setting_is_refused_naming_the_variable(monkeypatch):
    monkeypatch.setenv(allocator.ENV_VAR, "jemalloc")
    with pytest.raises(ValueError, match="GEOADAPT_ALLOCATOR must be 'tuned'.*'jemalloc'"):
        allocator.tune_allocator()
    monkeypatch.setenv(allocator.ENV_VAR, "system")
    assert allocator.tune_allocator() is None


def test_cli_reports_a_bad_setting_in_one_line(monkeypatch, capsys):
    from geoadapt_jax import cli

    monkeypatch.setenv(allocator.ENV_VAR, "fast")
    assert cli.main(["describe", str(REPO_ROOT)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("geoadapt describe: GEOADAPT_ALLOCATOR must be") and "Traceback" not in err


RELEASE_PROBE = r"""
import json, os
from geoadapt_jax import allocator
allocator.tune_allocator()
import numpy as np

def rss():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

def growth_of_alloc():
    r0 = rss()
    a = np.ones(64 << 20, np.uint8)
    grew = rss() - r0
    del a
    return grew

growth_of_alloc()
kept = growth_of_alloc()
released = allocator.release_free_memory()
print(json.dumps({"tuned": allocator.is_tuned(), "kept": kept, "released": released, "after": growth_of_alloc()}))
"""


@pytest.mark.skipif(allocator._libc() is None, reason="needs glibc (malloc_trim)")
def test_release_free_memory_makes_growth_measurable_again():
    # Under the tuned allocator a freed 64 MiB block stays resident, so the same allocation
    # again adds no resident memory; after release_free_memory() it adds its 64 MiB again.
    env = {**os.environ, allocator.ENV_VAR: "tuned"}
    out = subprocess.run([sys.executable, "-c", RELEASE_PROBE], env=env, cwd=REPO_ROOT, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    r = json.loads(out.stdout.strip().splitlines()[-1])
    assert r["tuned"] and r["released"]
    assert r["kept"] < 8 << 20 and r["after"] > 48 << 20
    assert not allocator.is_tuned()  # this suite's own process keeps glibc as it comes
