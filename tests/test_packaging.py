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

    for name in ["GMM", "Frames", "TPGMM", "DMP", "WrappedGMM", "SpringDamperSystem"]:
        assert getattr(tg, name) is not None, name
    for mod in ["gaussian", "gmm", "gmr", "init", "frames", "tpgmm", "baselines", "kinematics", "plotting"]:
        assert getattr(tg, mod).__name__ == f"torch_tpgmm.{mod}"
    for name in ["MultiStreamGMR", "PGMM", "GPRTrajectoryDatabase", "ParametricDMP", "DMPGPR", "HMM"]:
        assert getattr(tg.baselines, name) is not None, name
    assert callable(tg.kinematics.load_robot)
