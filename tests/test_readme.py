"""The README is a user's guide that runs as written.

Every ```python block of README.md is executed (each in a fresh namespace, in a temporary folder);
a ``# prints V`` comment after a ``print`` is checked against what the block printed. The README
stays short (at most 300 lines, none over 110 characters), tells no history, names the two
commands, and links only to files that exist (pages of the docs site that other branches write
are listed in ``PAGES_WRITTEN_ELSEWHERE``).
"""
from __future__ import annotations

import contextlib
import io
import re
import warnings
from pathlib import Path

import pytest
import torch

import torch_tpgmm as tg

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"```python\n(.*?)```", README, re.S)
#: docs pages linked from the README that land with another branch (the main job's report)
PAGES_WRITTEN_ELSEWHERE: set[str] = set()


def _expected_prints(block: str) -> list[str]:
    return re.findall(r"print\(.*#\s*prints\s+(\S+)\s*$", block, re.M)


@pytest.mark.usefixtures("single_thread")
@pytest.mark.parametrize("index", range(len(BLOCKS)), ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_python_block_runs(index, tmp_path, monkeypatch):
    block = BLOCKS[index]
    monkeypatch.chdir(tmp_path)
    out = io.StringIO()
    namespace: dict = {"__name__": "__readme__"}
    with warnings.catch_warnings(), contextlib.redirect_stdout(out):
        warnings.simplefilter("error", tg.ConvergenceWarning)   # a new user's first fits converge
        exec(compile(block, f"README.md (python block {index})", "exec"), namespace)  # noqa: S102
    printed = out.getvalue().splitlines()
    expected = _expected_prints(block)
    for value, line in zip(expected, [ln for ln in printed if re.search(r"-?\d+\.\d+", ln)]):
        got = re.findall(r"-?\d+\.\d+", line)[-1]
        digits = len(value.split(".")[1])
        assert abs(float(got) - float(value)) <= 1.01 * 10 ** -digits, f"printed {got}, the README says {value}"
    assert len([ln for ln in printed if re.search(r"-?\d+\.\d+", ln)]) >= len(expected)


def test_quick_start_results(tmp_path, monkeypatch):
    """What the quick start shows holds: the reproduction follows the new situation, the fine-tuned
    tool passes the via-point."""
    monkeypatch.chdir(tmp_path)
    ns: dict = {}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(BLOCKS[0], "README.md (quick start)", "exec"), ns)  # noqa: S102
    assert ns["mean"].shape == (200, 2) and ns["cov"].shape == (200, 2, 2)
    assert ns["importance"].shape == (200, 2)
    assert float(ns["rms"]) < 0.1
    assert bool((torch.linalg.eigvalsh(ns["cov"]) > 0).all())
    ns = {}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(BLOCKS[1], "README.md (fine-tuning)", "exec"), ns)  # noqa: S102
    assert ns["result"].reduction > 0.9
    assert float((ns["poses"][50, :3, 3] - ns["target"]).norm()) < 0.01   # within 1 cm of the via-point
    ns = {}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(compile(BLOCKS[2], "README.md (your own data)", "exec"), ns)  # noqa: S102
    mean, new = ns["mean"], ns["new"]
    assert float((mean[0] - new.b[0, 1:]).norm()) < 0.05      # starts at the new start frame
    assert float((mean[-1] - new.b[1, 1:]).norm()) < 0.05     # ends at the new goal frame
    assert torch.equal(ns["same"].means, ns["model"].means)


def test_readme_is_a_short_users_guide():
    lines = README.splitlines()
    assert len(lines) <= 300, len(lines)
    long = [(i + 1, len(ln)) for i, ln in enumerate(lines) if len(ln) > 110]
    assert not long, long
    for heading in ("## Install", "## The two commands", "## Quick start", "## Your own data", "## Where to go next"):
        assert heading in README, heading
    assert "bash scripts/demo.sh results" in README and "bash scripts/test.sh" in README
    assert "pip install torch==2.13.0" in README
    history = re.findall(r"\b(was|were|before|previous(?:ly)?|no longer|this tree|the run before|quiet machine)\b",
                         README, re.I)
    assert not history, history


def test_readme_links_exist():
    targets = re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README)
    missing = [t for t in targets if not t.startswith("http") and t not in PAGES_WRITTEN_ELSEWHERE
               and not (ROOT / t).exists()]
    assert not missing, missing
    for path in re.findall(r"`((?:notebooks|examples)/[^`\s]+)`", README):
        assert (ROOT / path).exists(), path
    for name in re.findall(r"`(\w+\.ipynb)`", README):
        assert (ROOT / "notebooks" / name).is_file(), name
    for script in ("scripts/demo.sh", "scripts/test.sh"):
        assert (ROOT / script).is_file()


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
    docs = meta["optional-dependencies"]["docs"]
    assert any(d.startswith("mkdocs") for d in docs) and any(d.startswith("mkdocstrings") for d in docs)
