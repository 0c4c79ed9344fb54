"""Benchmark of issue 2: GMM EM vs scikit-learn, GMR vs the gmr package, EM scaling in N.

    python bench/bench_gmm.py            # the issue's setting (about a minute)
    python bench/bench_gmm.py --tiny     # smoke run (seconds)
    python bench/bench_gmm.py --profile  # also profile our EM iteration (torch.profiler)

Same data for both libraries, in the same process: 5 demonstrations x 1000 steps of
[t, x, y] (N = 5000, D = 3), K = 10, full covariances, float64, CPU, the same initial
parameters (one M-step from k-bins responsibilities, handed to scikit-learn as
``weights_init``, ``means_init``, ``precisions_init``), 100 iterations, ``tol = 0``.

EM time per iteration is reported two ways, for both libraries:
- ``total``: one ``fit`` of 100 iterations divided by 100 (includes the fit's fixed costs:
  input checks, scikit-learn's ``init_params`` pass, our centring);
- ``marginal``: (best fit of 101 iterations - best fit of 1 iteration) / 100, the cost of
  one more E+M step.
Every time is the median of ``--repeats`` runs. GMR uses one fixed, precomputed model
(the EM result) and 1000 query times; ours returns mean and covariance, gmr's ``predict``
the mean only (its covariance needs ``condition(...).to_mvn()`` per query, also timed).
Our ``regress`` keeps the query-independent conditioning terms of an unchanged mixture
between calls (``torch_tpgmm.mixtures.gmr``, memo checked by ``torch.equal`` on the
parameters); the row "memo cleared before each call" is the cost when the parameters change
between calls (gmr rebuilds its coefficients in every ``predict``).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torch_tpgmm.mixtures.gmm import GMM  # noqa: E402
from torch_tpgmm.exceptions import ConvergenceWarning  # noqa: E402

# timings run a fixed number of iterations: reaching max_iter is intended
warnings.simplefilter("ignore", ConvergenceWarning)
from torch_tpgmm.mixtures import gmr as gmr_module  # noqa: E402
from torch_tpgmm.mixtures.gmr import conditional_mixture, regress  # noqa: E402


def demos_txy(n_demos: int, n_steps: int, seed: int = 0) -> tuple[torch.Tensor, list[int]]:
    """``n_demos`` noisy, time-warped copies of a 2-D curve as rows [t, x, y] (float64)."""
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0.0, 1.0, n_steps, dtype=torch.float64)
    rows = []
    for _ in range(n_demos):
        warp = t ** (1.0 + 0.3 * (torch.rand((), generator=g, dtype=torch.float64) - 0.5))
        x = torch.sin(2 * torch.pi * warp) + 0.02 * torch.randn(n_steps, generator=g, dtype=torch.float64)
        y = torch.cos(torch.pi * warp) + 0.5 * warp + 0.02 * torch.randn(n_steps, generator=g, dtype=torch.float64)
        rows.append(torch.stack([t, x, y], -1))
    return torch.cat(rows), [n_steps] * n_demos


MIN_TIMES: dict[int, float] = {}  # best wall time of the last median_time call (key -1)
CPU_TIMES: dict[int, float] = {}  # median process CPU time (all threads) of the last call


def median_time(fn, repeats: int, warmup: int = 1, inner: int = 1) -> float:
    """Median wall time of ``repeats`` runs after ``warmup`` runs (the minimum is kept in
    ``MIN_TIMES`` under the last call's key ``-1``: on shared machines the best run is the
    least disturbed one). Each run times ``inner`` calls and reports the time per call
    (for sub-millisecond functions, where one call is at the timer's and the scheduler's
    noise level)."""
    for _ in range(warmup):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner)
        cpu.append((time.process_time() - c0) / inner)
    MIN_TIMES[-1] = min(times)
    CPU_TIMES[-1] = statistics.median(cpu)
    return statistics.median(times)


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else float("nan")


def load_average() -> str:
    try:
        return "load average %.1f %.1f %.1f" % os.getloadavg()
    except OSError:
        return "load average n/a"


def start_parameters(X, K, lengths):
    """One M-step from k-bins responsibilities: (weights, means, covariances) as float64 tensors."""
    g = GMM(K, X.shape[-1], dtype=X.dtype, init="kbins", max_iter=0).fit(X, lengths=lengths)
    return tuple(p.detach().clone() for p in (g.weights, g.means, g.covariances))


def ours_fit(X, start, n_iter, reg_covar=1e-6):
    g = GMM.from_parameters(*start)
    return g.set_params(init="none", max_iter=n_iter, tol=0.0, reg_covar=reg_covar, n_iter_no_change=n_iter + 1).fit(X)


def sklearn_fit(Xn, start, n_iter, reg_covar=1e-6):
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    w, m, c = (p.numpy() for p in start)
    sk = GaussianMixture(
        len(w), covariance_type="full", reg_covar=reg_covar, max_iter=n_iter, tol=0.0,
        weights_init=w, means_init=m, precisions_init=np.linalg.inv(c),
        init_params="random_from_data", random_state=0,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return sk.fit(Xn)


def bench_em(X, lengths, K, n_iter, repeats):
    Xn = X.numpy()
    start = start_parameters(X, K, lengths)
    ours_total = median_time(lambda: ours_fit(X, start, n_iter), repeats)
    ours_best, ours_cpu = MIN_TIMES[-1], CPU_TIMES[-1]
    sk_total = median_time(lambda: sklearn_fit(Xn, start, n_iter), repeats)
    sk_best, sk_cpu = MIN_TIMES[-1], CPU_TIMES[-1]
    # marginal cost: difference of the *best* runs (a difference of medians is too noisy on
    # shared machines)
    median_time(lambda: ours_fit(X, start, 1), repeats)
    ours_1 = MIN_TIMES[-1]
    median_time(lambda: ours_fit(X, start, n_iter + 1), repeats)
    ours_n1 = MIN_TIMES[-1]
    median_time(lambda: sklearn_fit(Xn, start, 1), repeats)
    sk_1 = MIN_TIMES[-1]
    median_time(lambda: sklearn_fit(Xn, start, n_iter + 1), repeats)
    sk_n1 = MIN_TIMES[-1]
    ours_fitted = ours_fit(X, start, n_iter)
    sk_fitted = sklearn_fit(Xn, start, n_iter)
    diff = max(
        np.abs(ours_fitted.means.detach().numpy() - sk_fitted.means_).max(),
        np.abs(ours_fitted.covariances.detach().numpy() - sk_fitted.covariances_).max(),
        np.abs(ours_fitted.weights.detach().numpy() - sk_fitted.weights_).max(),
    )
    ms = 1e3 / n_iter
    res = dict(
        ours_total=ours_total * ms, sk_total=sk_total * ms, ours_best=ours_best * ms, sk_best=sk_best * ms,
        ours_cpu=ours_cpu * ms, sk_cpu=sk_cpu * ms,
        ours_marginal=max(ours_n1 - ours_1, 0.0) * ms, sk_marginal=max(sk_n1 - sk_1, 0.0) * ms,
        max_param_diff=diff, model=ours_fitted,
    )
    return res


def bench_gmr(model, n_query, repeats, with_condition_loop=True, inner=20):
    """GMR timings; every sample is the mean of ``inner`` calls (same for both libraries)."""
    import gmr

    w, mu, cov = (p.detach().clone() for p in (model.weights, model.means, model.covariances))
    ref_model = gmr.GMM(n_components=len(w), priors=w.numpy(), means=mu.numpy(), covariances=cov.numpy())
    tq = torch.linspace(0.0, 1.0, n_query, dtype=torch.float64)[:, None]
    tq_np = tq.numpy()
    idx = np.array([0])
    out = {}
    out["ours_regress"] = median_time(lambda: regress(w, mu, cov, tq, [0], [1, 2]), repeats, inner=inner)
    out["ours_regress_best"], out["ours_regress_cpu"] = MIN_TIMES[-1], CPU_TIMES[-1]

    def regress_unmemoised():  # as if the parameters changed before every call
        gmr_module._MEMO.clear()
        return regress(w, mu, cov, tq, [0], [1, 2])
    out["ours_regress_nomemo"] = median_time(regress_unmemoised, repeats, inner=inner)
    out["ours_regress_nomemo_cpu"] = CPU_TIMES[-1]
    cm = conditional_mixture(w, mu, cov, [0], [1, 2])
    out["ours_precomputed"] = median_time(lambda: cm(tq), repeats, inner=inner)
    with torch.no_grad():
        out["ours_module_nograd"] = median_time(lambda: model.regress(tq, [0], [1, 2]), repeats, inner=inner)
    out["gmr_predict"] = median_time(lambda: ref_model.predict(idx, tq_np), repeats, inner=inner)
    out["gmr_predict_best"], out["gmr_predict_cpu"] = MIN_TIMES[-1], CPU_TIMES[-1]
    if with_condition_loop:
        def loop():
            return [ref_model.condition(idx, q).to_mvn() for q in tq_np]

        out["gmr_condition_loop"] = median_time(loop, max(1, repeats // 3), warmup=0)
    mean, _ = regress(w, mu, cov, tq, [0], [1, 2])
    out["max_mean_diff"] = float(np.abs(mean.numpy() - ref_model.predict(idx, tq_np)).max())
    return {k: (v * 1e3 if not k.startswith("max") else v) for k, v in out.items()}



def bench_scaling(K, sizes, n_iter, repeats, with_sklearn):
    """ms per EM iteration (a whole fit of ``n_iter`` iterations / n_iter, fixed costs included)
    at each N; ``n_iter`` is an int or a dict N -> int."""
    rows = []
    for N in sizes:
        its = n_iter[N] if isinstance(n_iter, dict) else n_iter
        X, lengths = demos_txy(10, N // 10, seed=1)
        start = start_parameters(X, K, lengths)
        tn = median_time(lambda: ours_fit(X, start, its), repeats)
        row = dict(N=N, iters=its, ours=tn / its * 1e3, ours_best=MIN_TIMES[-1] / its * 1e3)
        if with_sklearn:
            Xn = X.numpy()
            sn = median_time(lambda: sklearn_fit(Xn, start, its), repeats)
            row["sklearn"] = sn / its * 1e3
        rows.append(row)
        del X
    return rows


def profile_em(X, lengths, K, n_iter):
    from torch.profiler import ProfilerActivity, profile

    start = start_parameters(X, K, lengths)
    ours_fit(X, start, 5)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=False) as prof:
        ours_fit(X, start, n_iter)
    print(f"\n== torch.profiler: our fit, {n_iter} EM iterations, N={X.shape[0]}, K={K} ==")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=18))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true", help="small sizes, a smoke run of a few seconds")
    p.add_argument("--repeats", type=int, default=None, help="runs per timing (median); default 7 (tiny: 2)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's)")
    p.add_argument("--profile", action="store_true", help="profile our EM with torch.profiler")
    p.add_argument("--no-sklearn-scaling", action="store_true", help="skip scikit-learn in the N-scaling table")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    tiny = args.tiny
    repeats = args.repeats or (2 if tiny else 7)
    n_demos, n_steps, K, n_iter = (5, 100, 4, 5) if tiny else (5, 1000, 10, 100)
    sizes = [1_000, 10_000] if tiny else [10_000, 100_000, 1_000_000]
    scale_iter = {1_000: 5, 10_000: 2} if tiny else {10_000: 50, 100_000: 10, 1_000_000: 5}
    scale_repeats = 1 if tiny else 3

    import sklearn
    import gmr

    print(f"torch {torch.__version__} ({torch.get_num_threads()} threads), scikit-learn {sklearn.__version__}, "
          f"gmr {gmr.__version__}, numpy {np.__version__}; float64 CPU; median of {repeats} runs; {load_average()}")

    X, lengths = demos_txy(n_demos, n_steps)
    em = bench_em(X, lengths, K, n_iter, repeats)
    print(f"\n== EM: N={X.shape[0]} ({n_demos} demos x {n_steps}), D=3, K={K}, full, {n_iter} iterations, same start ==")
    print(f"{'':10s} {'total ms/it':>12s} {'marginal ms/it':>15s} {'best total ms/it':>17s} {'CPU ms/it':>10s}")
    print(f"{'ours':10s} {em['ours_total']:12.3f} {em['ours_marginal']:15.3f} {em['ours_best']:17.3f} {em['ours_cpu']:10.3f}")
    print(f"{'sklearn':10s} {em['sk_total']:12.3f} {em['sk_marginal']:15.3f} {em['sk_best']:17.3f} {em['sk_cpu']:10.3f}")
    r_tot = _ratio(em["ours_total"], em["sk_total"])
    r_mar = _ratio(em["ours_marginal"], em["sk_marginal"])
    print(f"ratio ours/sklearn: total {r_tot:.3f} (1/{_ratio(1, r_tot):.1f}), marginal {r_mar:.3f} (1/{_ratio(1, r_mar):.1f}); "
          f"target <= 0.2 (on total) -> {'OK' if r_tot <= 0.2 else 'MISSED'}")
    print(f"best-of ratio ours/sklearn: {_ratio(em['ours_best'], em['sk_best']):.3f}; "
          f"CPU-time ratio (process time of all threads; robust to other load): {_ratio(em['ours_cpu'], em['sk_cpu']):.3f}")
    print(f"max |ours - sklearn| over weights, means, covariances after {n_iter} iterations: {em['max_param_diff']:.2e}")

    n_query = 100 if tiny else 1000
    gm = bench_gmr(em["model"], n_query, repeats, with_condition_loop=not tiny, inner=2 if tiny else 20)
    print(f"\n== GMR: {n_query} queries, K={K}, 1 input, 2 outputs, fixed model ==")
    print(f"ours regress() (mean + covariance, from raw parameters; memo): {gm['ours_regress']:.3f} ms (best {gm['ours_regress_best']:.3f}, CPU {gm['ours_regress_cpu']:.3f})")
    print(f"ours regress(), memo cleared before each call:            {gm['ours_regress_nomemo']:.3f} ms "
          f"(CPU {gm['ours_regress_nomemo_cpu']:.3f}; ratio to gmr {_ratio(gm['ours_regress_nomemo'], gm['gmr_predict']):.3f}, "
          f"CPU {_ratio(gm['ours_regress_nomemo_cpu'], gm['gmr_predict_cpu']):.3f}; parameters changing every call)")
    print(f"ours ConditionalMixture (precomputed, mean + covariance): {gm['ours_precomputed']:.3f} ms")
    print(f"ours GMM.regress under no_grad:                           {gm['ours_module_nograd']:.3f} ms")
    print(f"gmr GMM.predict (mean only):                              {gm['gmr_predict']:.3f} ms (best {gm['gmr_predict_best']:.3f}, CPU {gm['gmr_predict_cpu']:.3f})")
    if "gmr_condition_loop" in gm:
        print(f"gmr condition().to_mvn() per query (mean + covariance):   {gm['gmr_condition_loop']:.1f} ms")
    speed = _ratio(gm["gmr_predict"], gm["ours_regress"])
    print(f"speed-up gmr.predict / ours regress(): {speed:.1f}x (ratio ours/theirs {_ratio(1, speed):.3f}, "
          f"CPU-time ratio {_ratio(gm['ours_regress_cpu'], gm['gmr_predict_cpu']):.3f}); "
          f"target >= 5x -> {'OK' if speed >= 5 else 'MISSED'}; max |mean diff| {gm['max_mean_diff']:.1e}")
    speed_pre = _ratio(gm["gmr_predict"], gm["ours_precomputed"])
    print(f"speed-up gmr.predict / ours precomputed ConditionalMixture: {speed_pre:.1f}x "
          f"-> {'OK' if speed_pre >= 5 else 'MISSED'} (gmr has no precomputation step: predict rebuilds its "
          f"regression coefficients on every call)")

    rows = bench_scaling(K, sizes, scale_iter, scale_repeats, with_sklearn=not args.no_sklearn_scaling)
    print(f"\n== EM scaling in N: D=3, K={K}, fit time / iterations (median of {scale_repeats}) ==")
    head = f"{'N':>10s} {'its':>4s} {'ours ms/it':>11s} {'best':>8s} {'per 1e4 pts':>12s}"
    if not args.no_sklearn_scaling:
        head += f" {'sklearn ms/it':>14s} {'ratio':>7s}"
    print(head)
    for r in rows:
        line = f"{r['N']:>10d} {r['iters']:>4d} {r['ours']:11.2f} {r['ours_best']:8.2f} {r['ours'] / (r['N'] / 1e4):12.3f}"
        if "sklearn" in r:
            line += f" {r['sklearn']:14.2f} {_ratio(r['ours'], r['sklearn']):7.3f}"
        print(line)
    if len(rows) > 1:
        slope = np.polyfit(np.log([r["N"] for r in rows]), np.log([max(r["ours"], 1e-9) for r in rows]), 1)[0]
        print(f"log-log slope of ms/it against N: {slope:.2f} (1 = linear)")

    if args.profile:
        profile_em(X, lengths, K, 20 if not tiny else 3)
    print(f"\n{load_average()} at the end (2 shared cores: above ~1 the timings are disturbed)")


if __name__ == "__main__":
    main()
