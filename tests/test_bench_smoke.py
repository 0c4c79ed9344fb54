"""Smoke-run every ``bench/*.py --tiny`` so benchmarks cannot rot.

Parametrised over the glob at collection time: benchmarks that other engineers add later
are picked up automatically, and with none present the single placeholder case skips.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCHES = sorted((ROOT / "bench").glob("*.py"))
TIMEOUT_S = float(os.environ.get("TORCH_TPGMM_BENCH_TIMEOUT", "120"))


@pytest.mark.parametrize(
    "script", BENCHES or [None], ids=[p.name for p in BENCHES] or ["no-benchmarks"]
)
def test_bench_tiny_runs(script):
    if script is None:
        pytest.skip("no bench/*.py scripts yet")
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("OMP_NUM_THREADS", "1")
    try:
        proc = subprocess.run(
            [sys.executable, str(script), "--tiny"],
            cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"{script.name} --tiny took longer than {TIMEOUT_S:.0f} s:\n{exc.stdout or ''}")
    assert proc.returncode == 0, f"{script.name} --tiny failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    assert proc.stdout.strip(), f"{script.name} --tiny printed nothing"
