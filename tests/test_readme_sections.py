"""The README's sections for a new user run as written, and the package metadata is complete."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _section(title: str) -> str:
    assert f"## {title}" in README, title
    return README.split(f"## {title}", 1)[1].split("\n## ", 1)[0]


@pytest.mark.usefixtures("single_thread")
def test_your_own_demonstrations_block_runs():
    blocks = re.findall(r"```python\n(.*?)```", _section("Your own demonstrations"), re.S)
    assert len(blocks) == 1
    namespace: dict = {}
    import warnings

    import torch_tpgmm as tg

    with warnings.catch_warnings():
        # a new user's first fit, with the defaults, converges (192 iterations; it warned at max_iter=100)
        warnings.simplefilter("error", tg.ConvergenceWarning)
        exec(compile(blocks[0], "README.md (Your own demonstrations)", "exec"), namespace)  # noqa: S102
    assert namespace["model"].converged_
    mean, cov, new = namespace["mean"], namespace["cov"], namespace["new"]
    assert mean.shape == (100, 2) and cov.shape == (100, 2, 2)
    # the reproduction starts at the new start frame and ends at the new goal frame
    assert float((mean[0] - new.b[0, 1:]).norm()) < 0.05
    assert float((mean[-1] - new.b[1, 1:]).norm()) < 0.05  # measured 0.022
    assert bool((torch.linalg.eigvalsh(cov) > 0).all())
    assert "Frames.from_poses" in blocks[0] and ".fit(" in blocks[0] and ".regress(" in blocks[0]


def test_new_user_sections_present():
    for title in ("Your own demonstrations", "Notebooks and examples", "Choosing K", "When EM does not converge"):
        _section(title)
    nb = _section("Notebooks and examples")
    for path in re.findall(r"`((?:notebooks|examples)/[^`]+)`", nb):
        assert (ROOT / path.split()[0]).is_file(), path
    assert "bic(X)" in _section("Choosing K")


def test_package_metadata():
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert meta["authors"] and all("name" in a for a in meta["authors"])
    assert meta["license"] and (ROOT / "LICENSE").is_file()
    cls = meta["classifiers"]
    assert any(c.startswith("License :: OSI Approved") for c in cls)
    assert any(c.startswith("Programming Language :: Python :: 3") for c in cls)
    assert "Topic :: Scientific/Engineering :: Artificial Intelligence" in cls
    assert meta["keywords"] and meta["urls"]
