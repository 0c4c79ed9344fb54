"""Many skills at once (issue 24, item 3): B TP-GMMs fitted in one call against a loop of B fits.

    python bench/bench_batch.py                 # B = 32 skills
    python bench/bench_batch.py --skills 8      # other B
    python bench/bench_batch.py --tiny          # smoke run (seconds)
    python bench/bench_batch.py --json          # one JSON line last (bench/run_all.py)

Each skill: the reaching task (``datasets.synthetic.reaching_task``, its own seed) with 6
demonstrations of 100 steps, frames fixed within each demonstration and given per demonstration
(P = 2, D = 3), K = 4, thesis E-step, 30 EM iterations (``tol=0``), float64, one thread. Timed
(median of ``--repeats``, the two ways interleaved): the fit, ``TPGMM(..., batch_shape=(B,))``
against B single fits in a Python loop; and the reproduction, one batched TP-GMR of 100 steps plus
the spring-damper loop (3.15) of every skill (``SpringDamperSystem.rollout``) against a loop of B
rollouts. Ours only: no peer fits a batch of TP-GMMs. Absolute times on the machine of the run.
"""
from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import limit_blas_threads, load_average, median_time  # noqa: E402

limit_blas_threads()

import torch  # noqa: E402

import torch_tpgmm as tg  # noqa: E402
from torch_tpgmm.datasets.synthetic import reaching_task  # noqa: E402
from torch_tpgmm.dynamics import SpringDamperSystem  # noqa: E402

warnings.simplefilter("ignore")  # fixed iteration counts: ConvergenceWarning on purpose
F64 = torch.float64


def skills(B: int, M: int, T: int):
    """B reaching skills: X (B, M T, 3), frames per demonstration (B, M, P = 2), lengths."""
    Xs, A, b = [], [], []
    for s in range(B):
        d = reaching_task(n_demos=M, n_steps=T, moving=False, random_state=s)
        idx = torch.arange(M) * T
        Xs.append(d.X), A.append(d.frames.A[idx]), b.append(d.frames.b[idx])
    return torch.stack(Xs), tg.Frames(torch.stack(A), torch.stack(b)), [T] * M


def run(B: int, M: int, T: int, n_iter: int, repeats: int) -> dict:
    torch.set_num_threads(1)
    X, fr, L = skills(B, M, T)
    kw = dict(max_iter=n_iter, tol=0.0, dtype=F64)

    def fit_batch():
        return tg.TPGMM(4, 2, 3, batch_shape=(B,), **kw).fit(X, fr, lengths=L)

    def fit_loop():
        return [tg.TPGMM(4, 2, 3, **kw).fit(X[b], fr[b], lengths=L) for b in range(B)]

    batch, singles = fit_batch(), fit_loop()
    diff = max(float((batch.means[b] - singles[b].means).abs().max() / singles[b].means.abs().max())
               for b in range(B))
    query = fr[:, 0]  # each skill's first demonstration's frames (B,)
    rng = (1.0, 1e3)
    sys_b = SpringDamperSystem(batch, kP=100.0, precision_range=rng)
    sys_s = [SpringDamperSystem(m, kP=100.0, precision_range=rng) for m in singles]

    def roll_batch():
        return sys_b.rollout(T, 0.01, query)

    def roll_loop():
        return [s.rollout(T, 0.01, query[b]) for b, s in enumerate(sys_s)]

    rdiff = max(float((roll_batch().x[b] - r.x).abs().max()) for b, r in enumerate(roll_loop()))
    times = {k: [] for k in ("fit_batch", "fit_loop", "roll_batch", "roll_loop")}
    for _ in range(repeats):  # interleaved A/B
        times["fit_batch"].append(median_time(fit_batch, 1, warmup=0))
        times["fit_loop"].append(median_time(fit_loop, 1, warmup=0))
        times["roll_batch"].append(median_time(roll_batch, 1, warmup=0))
        times["roll_loop"].append(median_time(roll_loop, 1, warmup=0))
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    return {"skills": B, "demos": M, "steps": T, "iterations": n_iter, "median_s": med, "raw_s": times,
            "max_rel_diff_means": diff, "max_abs_diff_rollout": rdiff, "load": load_average()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--skills", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    B, M, T, n, r = (3, 2, 20, 3, 1) if a.tiny else (a.skills, 6, 100, 30, a.repeats)
    res = run(B, M, T, n, r)
    m = res["median_s"]
    print(f"B={B} skills, {M} demos x {T} steps each, P=2, D=3, K=4, {n} EM iterations; {res['load']}")
    print(f"fit:       one batched call {m['fit_batch']:.3f} s, loop of {B} fits {m['fit_loop']:.3f} s "
          f"(ratio {m['fit_batch'] / m['fit_loop']:.3f}); largest relative difference of the means "
          f"{res['max_rel_diff_means']:.1e}")
    print(f"reproduce: one batched rollout {m['roll_batch'] * 1e3:.1f} ms, loop of {B} rollouts "
          f"{m['roll_loop'] * 1e3:.1f} ms (ratio {m['roll_batch'] / m['roll_loop']:.3f}); largest difference "
          f"{res['max_abs_diff_rollout']:.1e}")
    if a.json:
        print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
