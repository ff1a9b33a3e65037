"""The quality configs: the demo's config with exactly the fields of QUALITY changed, for the
simulated forest and the KITTI BEV targets; bad arguments are refused."""

import pytest

from experiments import synthetic_urban_to_forest as forest
from experiments import synthetic_urban_to_kitti_bev as kitti_bev


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _expected_changes():
    return {f"{s}.{k}": v for s, fields in forest.QUALITY.items() for k, v in _flat(fields).items()}


@pytest.mark.parametrize("make", [lambda q: forest.get_config("quality" if q else None),
                                  lambda q: kitti_bev.get_config("05,quality" if q else "05"),
                                  lambda q: kitti_bev.get_config("quality,02" if q else "02")],
                         ids=["forest", "kitti_bev_05", "kitti_bev_02"])
def test_quality_changes_only_its_fields(make):
    demo, quality = _flat(make(False).to_dict()), _flat(make(True).to_dict())
    changed = {k for k in set(demo) | set(quality) if demo.get(k) != quality.get(k)}
    expected = _expected_changes()
    assert changed - {"experiment"} == {k for k in expected if demo.get(k) != expected[k]}
    assert changed - {"experiment"}, "the quality config changes nothing"
    for k, v in expected.items():
        assert quality[k] == (list(v) if isinstance(v, tuple) else v) or quality[k] == v, k
    assert quality["experiment"] == demo["experiment"] + "_quality"


@pytest.mark.parametrize("arg", ["smoke,quality", "05,02", "quality,07", "fast", "05,quality,short", "smoke,short"])
def test_bad_arguments_are_refused(arg):
    with pytest.raises(ValueError, match="must be one of"):
        kitti_bev.get_config(arg)


def test_forest_bad_argument_names_the_choices():
    with pytest.raises(ValueError, match="'quality'"):
        forest.get_config("qualty")


def test_documented_flag_reaches_the_quality_config(tmp_path):
    """`--config=experiments/synthetic_urban_to_kitti_bev.py:05,quality`, the README's command, parsed
    by the same ml-collections flag experiments/run.py defines: the comma stays in the argument."""
    import subprocess
    import sys

    from _paths import REPO_ROOT

    code = ("from absl import flags; from ml_collections import config_flags; import sys\n"
            "c = config_flags.DEFINE_config_file('config', None, 'x')\n"
            "flags.FLAGS(sys.argv)\n"
            "print(c.value.experiment, c.value.adapt.epochs, c.value.adapt.steps_per_epoch)\n")
    for arg, want in (("05,quality", "synthetic_urban_to_kitti_bev_05_quality 10 240"),
                      ("02,short", "synthetic_urban_to_kitti_bev_02_short 3 80"),
                      ("05", "synthetic_urban_to_kitti_bev_05 6 240")):
        res = subprocess.run([sys.executable, "-c", code, f"--config=experiments/synthetic_urban_to_kitti_bev.py:{arg}"],
                             cwd=REPO_ROOT, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr[-2000:]
        assert res.stdout.strip() == want, res.stdout
