"""Shared test harness.

* Four simulated CPU devices are configured before JAX starts, so multi-device code can be tested
  on this machine; single-device code keeps running on ``jax.devices()[0]`` unchanged.
* NaN/Inf debugging is on for every test (``jax_debug_nans`` / ``jax_debug_infs``); a test that
  deliberately produces non-finite values opts out with ``@pytest.mark.allow_nonfinite``.
* ``key`` hands out a fresh PRNG key per test (derived from the test's node id, so reruns are
  reproducible), ``make_key`` hands out as many as a test needs.
* ``real_data`` points at ``../shared/data/real`` and skips the test with a clear message where
  it is absent.
"""

from __future__ import annotations

import hashlib
import os
import pathlib

# Must happen before jax initialises its backends.
# The suite, and the runs it starts, keep glibc's allocator as it comes: the entry points' tuned
# allocator (geoadapt_jax.allocator) is tested in processes of its own (tests/test_allocator.py).
os.environ.setdefault("GEOADAPT_ALLOCATOR", "system")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
_flags = os.environ.get("XLA_FLAGS", "")
if "xla_force_host_platform_device_count" not in _flags:
    os.environ["XLA_FLAGS"] = (_flags + " --xla_force_host_platform_device_count=4").strip()

import jax  # noqa: E402
import pytest  # noqa: E402

from _paths import REAL_DATA, REPO_ROOT  # noqa: E402,F401


def pytest_configure(config):
    config.addinivalue_line("markers", "allow_nonfinite: test produces NaN/Inf on purpose")
    config.addinivalue_line("markers", "multidevice: needs the 4 simulated CPU devices")


@pytest.fixture(autouse=True)
def _debug_nonfinite(request):
    if request.node.get_closest_marker("allow_nonfinite"):
        yield
        return
    with jax.debug_nans(True), jax.debug_infs(True):
        yield


@pytest.fixture
def key(request):
    """A fresh PRNG key, deterministic per test."""
    seed = int.from_bytes(hashlib.sha256(request.node.nodeid.encode()).digest()[:4], "little")
    return jax.random.key(seed)


@pytest.fixture
def make_key(key):
    """``make_key()`` returns a new independent key on every call within the test."""
    counter = iter(range(1 << 30))
    return lambda: jax.random.fold_in(key, next(counter))


@pytest.fixture
def cpu_devices():
    """The simulated CPU devices (4); skips if the backend could not provide them."""
    devs = jax.devices("cpu")
    if len(devs) < 4:
        pytest.skip(f"needs 4 simulated CPU devices, have {len(devs)} (XLA_FLAGS set too late?)")
    return devs[:4]


@pytest.fixture(scope="session")
def real_data():
    """Path to ../shared/data/real; skips where it is absent."""
    if not REAL_DATA.is_dir():
        pytest.skip(f"real scans not found at {REAL_DATA} (expected ../shared/data/real beside the repo)")
    return REAL_DATA


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """One real pipeline run of the ``:smoke`` config (every stage, about 1.5 min), shared by the
    tests that need a workdir as the pipeline writes it: (config, workdir, results)."""
    from experiments import synthetic_urban_to_forest
    from geoadapt_jax import pipeline

    tmp = tmp_path_factory.mktemp("smoke")
    c = synthetic_urban_to_forest.get_config("smoke")
    c.source.root = c.target.root = str(tmp / "data")
    # The suite runs with 4 simulated devices; the mesh path is covered by test_distributed.py.
    c.distributed.data_parallel = False
    work = tmp / "work"
    results = pipeline.run_experiment(c, work)
    assert (work / "stages" / "adapt.json").is_file(), "the smoke run must adapt (see its pseudo thresholds)"
    return c, work, results
