"""The measured checks of docs/manifolds_and_control.md: agreement numbers and timings of
``tg.manifolds`` and ``tg.control``.

    python bench/manifolds_checks.py            # the docs' numbers (about a minute)
    python bench/manifolds_checks.py --tiny     # smoke run (seconds)

Prints, float64 unless said otherwise:
1. RiemannianGMM on Euclidean(3) against tg.GMM (the same k-bins start), RiemannianTPGMM on
   Euclidean(3) against tg.TPGMM (the via-point task, moving and partly unobserved frames,
   both E-steps): largest absolute differences of parameters, histories, scores, GMR;
2. S^3 transport against the R^4 formula (tests/reference/manifolds.py), exp/log round trip,
   antipodal invariance;
3. recovery of three quaternion clusters drawn with the exponential map (angle errors);
4. LQT: Riccati and batch forms against a dense NumPy KKT solve, and their timings
   (medians of interleaved runs) for growing horizons.
"""
from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from _common import limit_blas_threads, load_average  # noqa: E402

limit_blas_threads()

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torch_tpgmm as tg  # noqa: E402
from torch_tpgmm.datasets.via_points import via_point_task  # noqa: E402
from torch_tpgmm.manifolds import Euclidean, RiemannianGMM, RiemannianTPGMM, Sphere3  # noqa: E402
from torch_tpgmm.manifolds import gaussian as MG  # noqa: E402

from reference.manifolds import lqt_kkt, transport_r4  # noqa: E402  (tests/reference/manifolds.py)

D64 = torch.float64


def maxdiff(a, b) -> float:
    return float((torch.as_tensor(a).detach() - torch.as_tensor(b).detach()).abs().max())


def euclidean_agreement(n_per: int):
    g = torch.Generator().manual_seed(0)
    centres = torch.tensor([[0.0, 0, 0], [4, 0, 1], [0, 4, -1]], dtype=D64)
    X = torch.cat([c + torch.randn(n_per, 3, generator=g, dtype=D64) @ (0.6 * torch.randn(3, 3, generator=g, dtype=D64))
                   for c in centres])
    ref = tg.GMM(3, 3, dtype=D64).fit(X, lengths=[n_per] * 3)
    ours = RiemannianGMM(3, Euclidean(3), dtype=D64).fit(X, lengths=[n_per] * 3)
    t = torch.linspace(-1, 4, 50, dtype=D64)[:, None]
    (m1, c1), (m2, c2) = ours.regress(t, [0], [1, 2]), ref.regress(t, [0], [1, 2])
    print(f"RiemannianGMM(Euclidean(3)) vs GMM, N = {len(X)}: iterations {ours.n_iter_} / {ref.n_iter_}; max |diff| "
          f"weights {maxdiff(ours.weights, ref.weights):.1e}, means {maxdiff(ours.means, ref.means):.1e}, "
          f"covariances {maxdiff(ours.covariances, ref.covariances):.1e}, history "
          f"{maxdiff(ours.log_likelihood_history_, ref.log_likelihood_history_):.1e}, "
          f"GMR mean {maxdiff(m1, m2):.1e}, GMR covariance {maxdiff(c1, c2):.1e}")
    task = via_point_task(n_demos=6, n_steps=100)
    Xv = task.X.double()
    fr = tg.Frames(task.frames.A.double(), task.frames.b.double(), task.frames.mask)
    full = torch.nonzero(fr.mask.all(-1))[0, 0]
    f0 = tg.Frames(fr.A[full], fr.b[full])
    tt = torch.linspace(0, 1, 100, dtype=D64)[:, None]
    for e in ("thesis", "tensor"):
        ref = tg.TPGMM(4, 3, 3, dtype=D64).fit(Xv, fr, lengths=task.lengths, e_step=e)
        ours = RiemannianTPGMM(4, 3, Euclidean(3), e_step=e, dtype=D64).fit(Xv, fr, lengths=task.lengths)
        (m1, c1), (m2, c2) = ours.regress(tt, f0, [0], [1, 2]), ref.regress(tt, f0, [0], [1, 2])
        print(f"RiemannianTPGMM(Euclidean(3)) vs TPGMM, e_step={e}, N = {len(Xv)}, P = 3: iterations {ours.n_iter_} / "
              f"{ref.n_iter_}; max |diff| weights {maxdiff(ours.weights, ref.weights):.1e}, local means "
              f"{maxdiff(ours.means, ref.means):.1e}, local covariances {maxdiff(ours.covariances, ref.covariances):.1e}, "
              f"history {maxdiff(ours.log_likelihood_history_, ref.log_likelihood_history_):.1e}, score "
              f"{abs(ours.score(Xv, fr) - float(ref.score(Xv, fr).detach())):.1e}, TP-GMR mean {maxdiff(m1, m2):.1e}, "
              f"covariance {maxdiff(c1, c2):.1e}")


def sphere_checks(n: int):
    S3 = Sphere3()
    g = torch.Generator().manual_seed(1)
    q = S3.project(torch.randn(n, 4, generator=g, dtype=D64))
    b = S3.project(torch.randn(n, 4, generator=g, dtype=D64))
    v = torch.randn(n, 3, generator=g, dtype=D64)
    ours = S3.transport(v, b, q).numpy()
    ref = np.stack([transport_r4(vi, bi, qi) for vi, bi, qi in zip(v.numpy(), b.numpy(), q.numpy())])
    u = S3.log(q, b)
    back = S3.exp(u, b)
    print(f"S^3, {n} random pairs: transport vs the R^4 formula max |diff| {np.abs(ours - ref).max():.1e}; "
          f"exp(log) round trip max |1 - |<q, exp_b(log_b q)>|| {float(((back * q).sum(-1).abs() - 1).abs().max()):.1e}; "
          f"log_b(-q) - log_b(q) max {maxdiff(S3.log(-q, b), u):.1e}")
    mus = S3.project(torch.randn(3, 4, generator=g, dtype=D64))
    covs = torch.stack([torch.diag(torch.tensor(c, dtype=D64)) for c in
                        ([0.010, 0.020, 0.005], [0.030, 0.010, 0.010], [0.005, 0.008, 0.020])])
    X = torch.cat([MG.sample(S3, mus[k], covs[k], 300, g) for k in range(3)])
    X = torch.where(torch.rand(len(X), 1, generator=g, dtype=D64) < 0.5, -X, X)
    for dtype in (D64, torch.float32):
        t0 = time.perf_counter()
        m = RiemannianGMM(3, S3, init="kmeans", n_init=3, random_state=0, dtype=dtype).fit(X.to(dtype))
        dt = time.perf_counter() - t0
        d = S3.distance(m.means.detach().double().unsqueeze(1), mus.unsqueeze(0)).min(0).values
        print(f"quaternion clusters ({dtype}, 3 x 300, half the signs flipped): rotation-angle errors of the means "
              f"{', '.join(f'{2 * math.degrees(float(x)):.2f}' for x in d)} deg; fit {dt:.2f} s")


def lqt_checks(horizons, repeats: int):
    for T in horizons:
        g = torch.Generator().manual_seed(T)
        d = 3
        t = torch.linspace(0, 1, T, dtype=D64)
        p = torch.stack([torch.sin(3 * t + k) for k in range(d)], -1)
        mu = torch.cat([p, torch.gradient(p, spacing=(t,), dim=0)[0]], -1)
        A = torch.randn(T, 2 * d, 2 * d, generator=g, dtype=D64)
        Q = 100 * A @ A.transpose(-1, -2) / (2 * d)
        x0 = torch.randn(2 * d, generator=g, dtype=D64)
        dt, r = 0.01, 1e-3
        xr, ur = tg.control.lqt(mu, Q, x0, dt=dt, r=r)
        xb, ub = tg.control.lqt(mu, Q, x0, dt=dt, r=r, method="batch")
        xk, uk = lqt_kkt(mu.numpy(), Q.numpy(), x0.numpy(), dt, r)
        times = {"riccati": [], "batch": []}
        for _ in range(repeats):  # interleaved
            for method in times:
                t0 = time.perf_counter()
                tg.control.lqt(mu, Q, x0, dt=dt, r=r, method=method)
                times[method].append(time.perf_counter() - t0)
        print(f"LQT T = {T}, d = {d}: max |x diff| Riccati-batch {maxdiff(xr, xb):.1e}, Riccati-KKT "
              f"{np.abs(xr.numpy() - xk).max():.1e}, batch-KKT {np.abs(xb.numpy() - xk).max():.1e}; max |u diff| "
              f"Riccati-KKT {np.abs(ur.numpy() - uk).max():.1e}; median time Riccati "
              f"{1e3 * statistics.median(times['riccati']):.1f} ms, batch {1e3 * statistics.median(times['batch']):.1f} ms")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--threads", default="1")
    args = ap.parse_args()
    torch.set_num_threads(int(args.threads))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {load_average()}")
    euclidean_agreement(40 if args.tiny else 200)
    sphere_checks(50 if args.tiny else 1000)
    lqt_checks([20] if args.tiny else [50, 200, 800], 1 if args.tiny else 3)


if __name__ == "__main__":
    main()
