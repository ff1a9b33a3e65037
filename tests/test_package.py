"""The package's top-level names resolve to the functions of the submodules."""

import subprocess
import sys

import pytest

import geoadapt_jax


def test_public_names_are_the_submodules_functions():
    from geoadapt_jax import eval as ev
    from geoadapt_jax import gcc, io

    assert geoadapt_jax.recall_at_n is ev.recall_at_n
    assert geoadapt_jax.score_pairs is gcc.score_pairs
    assert geoadapt_jax.read_kitti_bin is io.read_kitti_bin
    for name in geoadapt_jax.__all__:
        assert getattr(geoadapt_jax, name) is not None
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        geoadapt_jax.nope


def test_importing_the_package_loads_no_submodule():
    code = "import sys, geoadapt_jax; print(any(m.startswith('geoadapt_jax.') for m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "False"
