"""Packaging: every subpackage is listed in pyproject.toml and the robots ship in the wheel."""
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "torch_tpgmm").rglob("__init__.py")}
    assert found <= listed, f"add to [tool.setuptools] packages: {sorted(found - listed)}"
    assert "torch_tpgmm.robots" in listed


def test_public_api_names():
    import torch_tpgmm as tg

    import torch.nn as nn

    from torch_tpgmm import baselines
    from torch_tpgmm.dmp import model as dmp_model
    from torch_tpgmm.dynamics import bimanual, spring_damper
    from torch_tpgmm.mixtures import frames, gmm, tpgmm, wrapped

    # each public name is the class defined in its module (not a stand-in), and the models are modules
    expected = {"GMM": gmm.GMM, "Frames": frames.Frames, "TPGMM": tpgmm.TPGMM, "DMP": dmp_model.DMP,
                "WrappedGMM": wrapped.WrappedGMM, "SpringDamperSystem": spring_damper.SpringDamperSystem,
                "BimanualSystem": bimanual.BimanualSystem}
    for name, cls in expected.items():
        assert getattr(tg, name) is cls, name
        assert isinstance(cls, type) and cls.__name__ == name, name
    for name in ["GMM", "TPGMM", "DMP", "WrappedGMM"]:
        assert issubclass(getattr(tg, name), nn.Module), name
    for name in ["MultiStreamGMR", "PGMM", "GPRTrajectoryDatabase", "ParametricDMP", "DMPGPR", "HMM"]:
        cls = getattr(baselines, name)
        assert isinstance(cls, type) and cls.__name__ == name and cls.__module__.startswith("torch_tpgmm.baselines."), name
        assert callable(getattr(cls, "fit")), name
        assert callable(getattr(cls, "regress", None) or getattr(cls, "rollout")), name
    assert callable(tg.robot.load_robot)


def test_every_public_name_and_subpackage_resolves():
    """``tg.<name>`` for every name of ``__all__`` (the lazy loader), and every subpackage's ``__all__``."""
    import importlib

    import torch_tpgmm as tg

    subpackages = {"core", "mixtures", "dmp", "dynamics", "baselines", "robot", "sim", "tasks", "experiments",
                   "plotting", "datasets"}
    assert subpackages <= set(tg.__all__)
    for name in tg.__all__:
        assert getattr(tg, name) is not None, name
    for sub in subpackages:
        mod = importlib.import_module(f"torch_tpgmm.{sub}")
        assert getattr(tg, sub) is mod
        for name in getattr(mod, "__all__", ()):
            assert getattr(mod, name) is not None, f"{sub}.{name}"
    for gone in ("gmm", "tpgmr", "urdf", "kinematics", "gaussian", "init"):
        assert not hasattr(tg, gone), gone


def test_import_does_not_load_heavy_dependencies():
    """``import torch_tpgmm`` (and the models) needs neither PyBullet nor matplotlib."""
    import subprocess
    import sys

    code = ("import sys, torch_tpgmm as tg; tg.GMM; tg.TPGMM; tg.DMP; tg.SpringDamperSystem; tg.robot; tg.sim; "
            "tg.plotting; print(sorted(m for m in ('pybullet', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_third_party_data_stay_out_of_the_distributions():
    """``tests/data`` (PbDlib's GPL-3.0 files and the releases' data, tests/data/README.md)
    ships in neither the wheel nor the sdist: no package or package data reaches it and no
    MANIFEST.in adds it. (Measured: the wheel and the sdist built from this tree hold no
    ``.mat`` file and nothing of ``tests/data``.)"""
    tomllib = pytest.importorskip("tomllib")

    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert not [p for p in cfg["packages"] if p == "tests" or p.startswith("tests.")]
    assert not [d for d in cfg.get("package-dir", {}).values() if d.startswith("tests")]
    globs = [g for patterns in cfg.get("package-data", {}).values() for g in patterns]
    assert not [g for g in globs if g.endswith((".mat", ".pt")) or "COPYING" in g]
    manifest = ROOT / "MANIFEST.in"
    assert not manifest.exists() or "tests/data" not in manifest.read_text()
    assert (ROOT / "tests" / "data" / "pbdlib-matlab" / "COPYING").read_text().startswith(
        "                    GNU GENERAL PUBLIC LICENSE\n                       Version 3, 29 June 2007")
