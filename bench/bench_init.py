"""Benchmark of issue 11 (bounded memory and linear time): k-means++ initialisation vs scikit-learn.

    python bench/bench_init.py             # the issue's setting: N = 2e6, D = 3, K = 10 (about a minute)
    python bench/bench_init.py --tiny      # smoke run (seconds)
    python bench/bench_init.py --clock cpu # process CPU time instead of wall time

Same data for both libraries, in the same process, one BLAS/OpenMP thread (``--threads``):
five well-separated Gaussian blobs plus noise, float64. Ours: ``torch_tpgmm.mixtures.initialisation.kmeans``
(k-means++ seeding, then Lloyd iterations until no assignment changes, at most 50: what
``GMM.fit(init="kmeans")`` runs); theirs: ``sklearn.cluster.KMeans(n_clusters=K,
init="k-means++", n_init=1)`` (its defaults: greedy k-means++ with 2 + log K trials, Lloyd
until ``tol = 1e-4`` or 300 iterations). Also printed: one GMM EM iteration on the same
data, to compare the initialisation with EM's cost. Times are medians of ``--repeats`` runs,
each with another random seed (both libraries).
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import limit_blas_threads, load_average, median_time, row  # noqa: E402

THREADS = limit_blas_threads()

import torch  # noqa: E402

from torch_tpgmm.mixtures import initialisation as initialisers  # noqa: E402
from torch_tpgmm.exceptions import ConvergenceWarning  # noqa: E402
from torch_tpgmm.mixtures.gmm import GMM  # noqa: E402


def blobs(N: int, D: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    centres = 4.0 * torch.randn(5, D, generator=g, dtype=torch.float64)
    label = torch.randint(0, 5, (N,), generator=g)
    return centres[label] + torch.randn(N, D, generator=g, dtype=torch.float64)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: N = 2e4")
    ap.add_argument("--n", type=int, default=2_000_000)
    ap.add_argument("--repeats", type=int, default=None, help="runs per timing (median); default 3 (tiny: 1)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    N, D, K = (20_000 if args.tiny else args.n), 3, 10
    repeats = args.repeats or (1 if args.tiny else 3)
    timer = time.process_time if args.clock == "cpu" else time.perf_counter
    X = blobs(N, D)
    Xn = X.numpy()
    print(f"k-means++ initialisation, N={N}, D={D}, K={K}, float64, {args.threads} thread(s), "
          f"{args.clock} time, median of {repeats}; {load_average()}")

    seeds = iter(range(10**6))  # a new seed per run: the iteration count depends on the seeding

    def ours():
        return initialisers.kmeans(X, K, random_state=torch.Generator().manual_seed(next(seeds)))

    t_ours = median_time(ours, repeats, warmup=0 if not args.tiny else 1, timer=timer)
    try:
        from sklearn.cluster import KMeans
        from threadpoolctl import threadpool_limits
    except ImportError:  # scikit-learn is in the test extra
        row("ours: init.kmeans (k-means++ + Lloyd)", t_ours)
        print("scikit-learn not installed: no peer timing")
        return

    def theirs():
        with threadpool_limits(args.threads):
            return KMeans(n_clusters=K, init="k-means++", n_init=1, random_state=next(seeds)).fit(Xn)

    t_theirs = median_time(theirs, repeats, warmup=0 if not args.tiny else 1, timer=timer)
    row("k-means++ + Lloyd: ours vs sklearn KMeans(n_init=1)", t_ours, t_theirs)
    R = ours()
    km = theirs()
    inertia_ours = float(((X - (R.t() @ X / R.sum(0).unsqueeze(-1))[R.argmax(-1)]) ** 2).sum())
    print(f"    inertia ours {inertia_ours:.6g}, sklearn {km.inertia_:.6g} (sklearn: {km.n_iter_} Lloyd iterations)")
    gmm = GMM(K, D, dtype=torch.float64)
    with warnings.catch_warnings():  # max_iter=1 on purpose: its ConvergenceWarning is expected
        warnings.simplefilter("ignore", ConvergenceWarning)
        gmm.set_params(init="kmeans", max_iter=1).fit(X)
        t_em = median_time(lambda: gmm.set_params(init="none", max_iter=1, tol=0.0).fit(X), repeats, timer=timer)
    row("one GMM EM iteration on the same data (warm start)", t_em)


if __name__ == "__main__":
    main()
