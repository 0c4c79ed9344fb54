"""The docs site builds strictly: ``mkdocs build --strict`` with the API reference from the docstrings.

Needs the ``docs`` extra (``pip install -e ".[docs]"``; ``scripts/install.sh`` installs it, so
CI runs this test). Outside CI a missing extra skips; in CI (``CI`` set) it fails.
"""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SUBPACKAGES = ("core", "mixtures", "manifolds", "control", "dmp", "dynamics", "baselines", "robot", "sim",
               "tasks", "experiments", "plotting", "datasets")


def _require_mkdocs():
    missing = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
               if _find(m) is None]
    if missing:
        message = f"the docs extra is not installed ({', '.join(missing)}): pip install -e '.[docs]'"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)


def _find(name):
    try:
        return importlib.util.find_spec(name)
    except ModuleNotFoundError:
        return None


def test_mkdocs_build_strict(tmp_path):
    _require_mkdocs()
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1", PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-5000:]
    warnings = [line for line in log.splitlines() if re.match(r"\s*(WARNING|ERROR)\b", line)]
    assert not warnings, "\n".join(warnings)
    site = tmp_path / "site"
    # every subpackage has its API page, generated from the docstrings
    for sub in SUBPACKAGES:
        page = (site / "api" / sub / "index.html").read_text()
        assert f'id="torch_tpgmm.{sub}"' in page, sub
    api = (site / "api" / "mixtures" / "index.html").read_text()
    assert 'id="torch_tpgmm.mixtures.TPGMM.fit"' in api
    robot = (site / "api" / "robot" / "index.html").read_text()
    assert 'id="torch_tpgmm.robot.Robot.forward_kinematics"' in robot
    # NumPy-style sections are parsed (a Parameters table, not a raw "----------" line)
    assert "----------" not in robot


def test_nav_lists_every_api_page_and_existing_pages():
    text = (ROOT / "mkdocs.yml").read_text()
    pages = re.findall(r":\s*([\w/.-]+\.md)\s*$", text, re.M)
    for page in pages:
        assert (ROOT / "docs" / page).is_file(), page
    for sub in SUBPACKAGES:
        assert f"api/{sub}.md" in pages, sub
        assert f"::: torch_tpgmm.{sub}" in (ROOT / "docs" / "api" / f"{sub}.md").read_text()
    assert "docstring_style: numpy" in text
