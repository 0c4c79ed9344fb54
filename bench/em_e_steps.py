"""Measure TP-GMM's two E-steps under the EM driver's rules (best iterate, n_iter_no_change).

For each task: the training score (exact mean log-likelihood of the product model) of the
returned model, the held-out score (new situations), the held-out reproduction error of
TP-GMR (t -> position, RMS in the task's length unit against the noise-free movement or the
held-out demonstration), iterations and ``converged_``.

Tasks: PbDlib Data02 (4 demos, 2 frames per demo, K = 3; leave-one-out: fit on 3, test on
the 4th; needs the fixture file, ``--data02 PATH``), the synthetic reaching task (6 demos,
moving frames, K = 6 as the README example; 20 new situations) and the via-point task (6
demos, frame 1 unseen in two, K = 6; 20 new situations), and a P = 8, D = 7, K = 20,
N = 4000 fit (training score only).

    python bench/em_e_steps.py [--tiny] [--data02 tests/data/pbdlib-matlab/Data02.mat]
"""
from __future__ import annotations

import argparse
import json
import math
import time
import warnings

import torch

import torch_tpgmm as tg
from torch_tpgmm.datasets.synthetic import reaching_ground_truth, reaching_task, sample_reaching_situations
from torch_tpgmm.datasets.via_points import sample_via_point_situations, via_point_ground_truth, via_point_task

CONFIGS = [("thesis", 1), ("thesis", 20), ("tensor", 20)]  # n_iter_no_change: 20 is the default
T_IN, X_OUT = [0], [1, 2]


def fit(K, P, D, X, frames, lengths, e_step, nic, max_iter):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tg.ConvergenceWarning)
        t0 = time.process_time()
        m = tg.TPGMM(K, P, D).fit(X, frames, lengths=lengths, e_step=e_step, n_iter_no_change=nic, max_iter=max_iter)
        cpu = time.process_time() - t0
    return m, cpu


def rms(mu, x):
    return float((mu - x).pow(2).sum(-1).mean().sqrt())


def held_out(m, X_test, frames_test):
    """X_test (M, T, 3), frames_test (M, T, P): mean score and mean RMS reproduction error."""
    scores, errs = [], []
    for j in range(X_test.shape[0]):
        scores.append(float(m.score(X_test[j], frames_test[j])))
        mu, _ = m.regress(X_test[j][:, T_IN], frames_test[j], T_IN, X_OUT)
        errs.append(rms(mu, X_test[j][:, X_OUT]))
    return sum(scores) / len(scores), sum(errs) / len(errs)


def row(task, e_step, nic, m, cpu, train, test_ll, test_err):
    return dict(task=task, e_step=e_step, n_iter_no_change=nic, n_iter=m.n_iter_, converged=m.converged_,
                train_ll=round(train, 4), test_ll=None if test_ll is None else round(test_ll, 4),
                test_rms=None if test_err is None else round(test_err, 4), cpu_s=round(cpu, 2))


def synthetic(task, n_test, quick, max_iter):
    out = []
    if task == "reaching":
        d = reaching_task(n_demos=6, n_steps=200, moving=True)
        Xt, ft = reaching_ground_truth(sample_reaching_situations(n_test, torch.Generator().manual_seed(7)), 200)
        K, P = 6, 2
    else:
        d = via_point_task(n_demos=6, n_steps=100)
        Xt, ft = via_point_ground_truth(sample_via_point_situations(n_test, torch.Generator().manual_seed(7)), 100)
        K, P = 6, 3
    for e_step, nic in CONFIGS:
        m, cpu = fit(K, P, 3, d.X, d.frames, d.lengths, e_step, nic, max_iter)
        out.append(row(task, e_step, nic, m, cpu, float(m.score(d.X, d.frames)), *held_out(m, Xt, ft)))
    return out


def data02(path, max_iter):
    import numpy as np
    import scipy.io

    s = scipy.io.loadmat(path)["s"][0]
    Xs = [torch.from_numpy(np.asarray(s[m]["Data0"], dtype=np.float64).T) for m in range(s.shape[0])]
    A = torch.from_numpy(np.stack([np.stack([s[m]["p"][0, j]["A"] for j in range(2)]) for m in range(4)]).astype(np.float64))
    b = torch.from_numpy(np.stack([np.stack([s[m]["p"][0, j]["b"][:, 0] for j in range(2)]) for m in range(4)]).astype(np.float64))
    out = []
    for e_step, nic in CONFIGS:
        acc = dict(train=0.0, ll=0.0, err=0.0, cpu=0.0, it=[], conv=[])
        for held in range(4):
            tr = [m for m in range(4) if m != held]
            X = torch.cat([Xs[m] for m in tr])
            fr = tg.Frames(A[tr], b[tr])
            m, cpu = fit(3, 2, 3, X, fr, [200] * 3, e_step, nic, max_iter)
            acc["train"] += float(m.score(X, fr, lengths=[200] * 3)) / 4
            ft = tg.Frames(A[held], b[held])
            acc["ll"] += float(m.score(Xs[held], ft)) / 4
            mu, _ = m.regress(Xs[held][:, T_IN], ft, T_IN, X_OUT)
            acc["err"] += rms(mu, Xs[held][:, X_OUT]) / 4
            acc["cpu"] += cpu
            acc["it"].append(m.n_iter_)
            acc["conv"].append(m.converged_)
        out.append(dict(task="Data02 (3 demos; the 4th held out)", e_step=e_step, n_iter_no_change=nic, n_iter=acc["it"],
                        converged=all(acc["conv"]), train_ll=round(acc["train"], 4), test_ll=round(acc["ll"], 4),
                        test_rms=round(acc["err"], 4), cpu_s=round(acc["cpu"], 2)))
    for e_step, nic in CONFIGS:  # all 4 demonstrations: training score and each demo from its own frames
        X = torch.cat(Xs)
        fr = tg.Frames(A, b)
        m, cpu = fit(3, 2, 3, X, fr, [200] * 4, e_step, nic, max_iter)
        err = sum(rms(m.regress(Xs[j][:, T_IN], tg.Frames(A[j], b[j]), T_IN, X_OUT)[0], Xs[j][:, X_OUT])
                  for j in range(4)) / 4
        out.append(row("Data02 (4 demos, own frames)", e_step, nic, m, cpu, float(m.score(X, fr, lengths=[200] * 4)), None, err))
    return out


def big(max_iter, N=4000, P=8, D=7, K=20):
    g = torch.Generator().manual_seed(0)
    M, T = 20, N // 20
    t = torch.linspace(0, 1, T, dtype=torch.float64)
    Q, _ = torch.linalg.qr(torch.randn(M, P, D - 1, D - 1, generator=g, dtype=torch.float64))
    A = torch.zeros(M, P, D, D, dtype=torch.float64)
    A[..., 0, 0] = 1
    A[..., 1:, 1:] = Q
    b = torch.cat([torch.zeros(M, P, 1, dtype=torch.float64), torch.randn(M, P, D - 1, generator=g, dtype=torch.float64)], -1)
    freq = torch.arange(1, D, dtype=torch.float64)
    local = torch.sin(math.pi * freq * t[:, None])  # (T, D-1), the same local shape seen from every frame
    glob = (A[:, :, None, 1:, 1:] @ local[None, None, :, :, None]).squeeze(-1) + b[:, :, None, 1:]  # (M, P, T, D-1)
    x = glob.mean(1) + 0.01 * torch.randn(M, T, D - 1, generator=g, dtype=torch.float64)
    X = torch.cat([t.expand(M, T)[..., None], x], -1).reshape(N, D)
    fr = tg.Frames(A, b)
    out = []
    for e_step, nic in CONFIGS:
        m, cpu = fit(K, P, D, X, fr, [T] * M, e_step, nic, max_iter)
        out.append(row(f"P={P}, D={D}, K={K}, N={N}", e_step, nic, m, cpu, float(m.score(X, fr, lengths=[T] * M)), None, None))
    return out


@torch.no_grad()
def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiny", action="store_true", help="a smoke run: 2 test situations, 10 iterations")
    ap.add_argument("--data02", default=None, help="path of PbDlib's Data02.mat (skipped if absent)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    torch.set_num_threads(1)
    max_iter = 10 if a.tiny else 200
    n_test = 2 if a.tiny else 20
    rows = synthetic("reaching", n_test, a.tiny, max_iter) + synthetic("via-point", n_test, a.tiny, max_iter)
    if a.data02:
        rows += data02(a.data02, max_iter)
    if not a.tiny:
        rows += big(max_iter)
    cols = ["task", "e_step", "n_iter_no_change", "n_iter", "converged", "train_ll", "test_ll", "test_rms", "cpu_s"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r[c]) for c in cols) + " |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
