"""All the headline benchmarks in one command: one table and the scaling plots (issue 24, item 6).

    python bench/run_all.py [--quick | --tiny] [--repeats R] [--out bench/results]

Writes to ``--out`` (default ``bench/results/``):

- ``run_all.md`` and ``run_all.json``: one row per benchmark with our time, the peer's time on
  the same data in the same process, the ratio ours / theirs, and the machine (CPU count, load
  average, versions);
- ``scaling.png``: log-log plots of the time of one EM iteration against N (GMM, and
  scikit-learn's), K, D (GMM) and P (TP-GMM, and the NumPy transcription of (3.4)-(3.7)), each with
  the fitted slope ``d log t / d log n`` in its legend.

Rows: GMM EM per iteration against scikit-learn ``GaussianMixture`` (the same start); GMR of
1000 queries without autograd against the ``gmr`` package's ``predict`` (a fixed model, and with
our memo of its conditioning terms cleared before every call); TP-GMM EM per iteration
against ``bench/numpy_tpgmm.py``; and, when their scripts are present, the data-parallel EM
(``bench/bench_distributed.py --json``: 2 gloo processes against 1) and the streaming EM
(``bench/bench_streaming.py --json``: peak memory and time per pass), run as subprocesses, and a
batch of TP-GMMs fitted and reproduced in one call against a loop over the skills
(``bench/bench_batch.py --json``, ours against ours).

Every time is the median of ``--repeats`` runs after a warm-up, one BLAS / OpenMP thread. On a
shared machine the ratios are the numbers to read; the absolute times move with the load (the
table records it). ``--quick`` (``--tiny``): small sizes, seconds, the CI smoke run.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import limit_blas_threads, load_average, median_time  # noqa: E402

limit_blas_threads()

import numpy as np  # noqa: E402
import torch  # noqa: E402

import torch_tpgmm as tg  # noqa: E402
from torch_tpgmm.mixtures import gmr as gmr_module  # noqa: E402
from torch_tpgmm.mixtures.gmr import regress as gmr_regress  # noqa: E402


# ----------------------------------------------------------------------------------- data
def _gmm_data(N: int, D: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    t = torch.linspace(0, 1, N, dtype=torch.float64)[:, None]
    freq = torch.arange(1, D, dtype=torch.float64)[None] * 3.0
    X = torch.cat([t, torch.sin(freq * t)], -1)
    return X + 0.02 * torch.randn(N, D, generator=g, dtype=torch.float64)


def _tp_data(P: int, n_demos: int = 6, T: int = 200, D: int = 3, seed: int = 0):
    """``n_demos`` demonstrations of ``[t, x, y]`` with P moving frames (random rotations)."""
    g = np.random.default_rng(seed)
    t = np.linspace(0, 1, T)
    Xs, As, bs = [], [], []
    for m in range(n_demos):
        xy = np.stack([np.sin(2 * t + m), np.cos(3 * t - m)], -1) + 0.01 * g.normal(size=(T, 2))
        Xs.append(np.c_[t, xy])
        ang = g.uniform(-1, 1, (T, P))
        A = np.zeros((T, P, D, D))
        A[..., 0, 0] = 1
        A[..., 1, 1], A[..., 1, 2], A[..., 2, 1], A[..., 2, 2] = np.cos(ang), -np.sin(ang), np.sin(ang), np.cos(ang)
        b = np.zeros((T, P, D))
        b[..., 1:] = g.normal(size=(T, P, 2)) * 0.1
        As.append(A)
        bs.append(b)
    return np.concatenate(Xs), np.concatenate(As), np.concatenate(bs), [T] * n_demos


# ----------------------------------------------------------------------------------- timings
def _marginal(fit, n: int, repeats: int) -> float:
    """Seconds per EM iteration as the marginal cost ``(t(4n) - t(n)) / (3n)`` of
    ``fit(iterations)``: the start, validation and bookkeeping of a fit cancel."""
    return max(median_time(lambda: fit(4 * n), repeats) - median_time(lambda: fit(n), repeats), 0.0) / (3 * n)


def gmm_iteration(N: int, D: int, K: int, repeats: int, peer: bool = True) -> dict:
    """Seconds per EM iteration (marginal cost, :func:`_marginal`): ours (``GMM.fit`` from the
    k-bins start, tol 0, the last iterate kept) and scikit-learn's from the same start."""
    X = _gmm_data(N, D)
    iters = 10

    def ours_fit(n):
        tg.GMM(K, D, max_iter=n, tol=0.0, n_iter_no_change=n + 1, keep="last").fit(X)
    out = {"ours_s": _marginal(ours_fit, iters, repeats), "N": N, "D": D, "K": K}
    if peer:
        from sklearn.mixture import GaussianMixture

        start = tg.GMM(K, D, max_iter=1).fit(X)
        w, mu = start.weights.detach().numpy(), start.means.detach().numpy()
        prec = np.linalg.inv(start.covariances.detach().numpy())
        Xn = X.numpy()

        def sk(n):
            GaussianMixture(K, covariance_type="full", max_iter=n, tol=0.0, weights_init=w, means_init=mu,
                            precisions_init=prec, reg_covar=1e-6).fit(Xn)
        out["peer_s"] = _marginal(sk, iters, repeats)
    return out


def gmr_queries(n_query: int, K: int, repeats: int) -> dict:
    """Seconds per call of GMR (mean and covariance) of ``n_query`` 1-D queries without autograd,
    against ``gmr.GMM.predict`` (mean only) on the same fitted model."""
    import gmr

    X = _gmm_data(5000, 3)
    model = tg.GMM(K, 3, max_iter=50).fit(X)
    w, mu, cov = (p.detach().clone() for p in (model.weights, model.means, model.covariances))
    ref = gmr.GMM(n_components=K, priors=w.numpy(), means=mu.numpy(), covariances=cov.numpy())
    tq = torch.linspace(0.0, 1.0, n_query, dtype=torch.float64)[:, None]
    tq_np, idx = tq.numpy(), np.array([0])
    inner = 20

    def ours():
        for _ in range(inner):
            gmr_regress(w, mu, cov, tq, [0], [1, 2])

    def ours_nomemo():  # the memo of the conditioning terms cleared: parameters changing every call
        for _ in range(inner):
            gmr_module._MEMO.clear()
            gmr_regress(w, mu, cov, tq, [0], [1, 2])

    def theirs():
        for _ in range(inner):
            ref.predict(idx, tq_np)
    return {"ours_s": median_time(ours, repeats) / inner, "peer_s": median_time(theirs, repeats) / inner,
            "ours_nomemo_s": median_time(ours_nomemo, repeats) / inner, "n_query": n_query, "K": K}


def tpgmm_iteration(P: int, repeats: int, peer: bool = True, T: int = 200) -> dict:
    """Seconds per TP-GMM EM iteration (the thesis E-step (3.4)), ours and the NumPy transcription
    ``bench/numpy_tpgmm.py`` from the same responsibilities."""
    import numpy_tpgmm as npt

    X, A, b, lengths = _tp_data(P, T=T)
    frames = tg.Frames(torch.as_tensor(A), torch.as_tensor(b))
    Xt = torch.as_tensor(X)
    K, iters = 6, 10

    def ours_fit(n):
        return tg.TPGMM(K, P, 3, max_iter=n, tol=0.0, n_iter_no_change=n + 1, keep="last").fit(
            Xt, frames, lengths=lengths)
    out = {"ours_s": _marginal(ours_fit, iters, repeats), "P": P, "N": len(X), "K": K}
    if peer:
        resp0 = ours_fit(1).predict_proba(Xt, frames, lengths=lengths).detach().numpy()
        out["peer_s"] = _marginal(lambda n: npt.fit(X, A, b, resp0, n), iters, repeats)
    return out


def _script_rows(name: str, args: list, timeout: float) -> dict | None:
    """``bench/<name> --json`` in a subprocess: its JSON output, or None when the script is absent
    or fails (the failure is recorded)."""
    path = HERE / name
    if not path.exists():
        return None
    env = dict(os.environ, OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    try:
        res = subprocess.run([sys.executable, str(path), "--json", *args], capture_output=True, text=True,
                             timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout} s"}
    if res.returncode != 0:
        return {"error": res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"exit {res.returncode}"}
    try:
        return json.loads(res.stdout.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        return {"error": "no JSON on the last line of its output"}


# ----------------------------------------------------------------------------------- scaling
def _slope(x, y) -> float:
    """Least-squares slope of ``log y`` against ``log x`` (NaN when a time is not positive)."""
    y = np.asarray(y, float)
    if not (y > 0).all():
        return float("nan")
    return float(np.polyfit(np.log(np.asarray(x, float)), np.log(y), 1)[0])


def scaling(quick: bool, repeats: int) -> dict:
    """EM time per iteration over N, K, D (GMM, with scikit-learn over N) and P (TP-GMM, with the
    NumPy transcription); each series with its fitted log-log slope."""
    Ns = [1000, 3000, 10000] if quick else [1000, 3000, 10000, 30000, 100000, 300000]
    Ks = [2, 4, 8] if quick else [2, 4, 8, 16, 32]
    Ds = [2, 4, 8] if quick else [2, 4, 8, 16]
    Ps = [1, 2, 4] if quick else [1, 2, 4, 8]
    out = {}
    rows = [gmm_iteration(N, 3, 10, repeats) for N in Ns]
    out["N"] = {"x": Ns, "ours": [r["ours_s"] for r in rows], "peer": [r["peer_s"] for r in rows],
                "peer_name": "scikit-learn", "what": "GMM EM iteration, D = 3, K = 10"}
    n = 2000 if quick else 5000
    rows = [gmm_iteration(n, 3, K, repeats, peer=False) for K in Ks]
    out["K"] = {"x": Ks, "ours": [r["ours_s"] for r in rows], "what": f"GMM EM iteration, N = {n}, D = 3"}
    rows = [gmm_iteration(n, D, 4, repeats, peer=False) for D in Ds]
    out["D"] = {"x": Ds, "ours": [r["ours_s"] for r in rows], "what": f"GMM EM iteration, N = {n}, K = 4"}
    rows = [tpgmm_iteration(P, repeats, T=200 if not quick else 50) for P in Ps]
    out["P"] = {"x": Ps, "ours": [r["ours_s"] for r in rows], "peer": [r["peer_s"] for r in rows],
                "peer_name": "NumPy (3.4)-(3.7)", "what": "TP-GMM EM iteration, 6 demonstrations, K = 6, D = 3"}
    for s in out.values():
        s["slope_ours"] = _slope(s["x"], s["ours"])
        if "peer" in s:
            s["slope_peer"] = _slope(s["x"], s["peer"])
    return out


def plot_scaling(scal: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2))
    for ax, (key, s) in zip(axes, scal.items()):
        ax.loglog(s["x"], np.array(s["ours"]) * 1e3, "o-", label=f"torch_tpgmm (slope {s['slope_ours']:.2f})")
        if "peer" in s:
            ax.loglog(s["x"], np.array(s["peer"]) * 1e3, "s--", label=f"{s['peer_name']} (slope {s['slope_peer']:.2f})")
        ax.set_xlabel({"N": "N (datapoints)", "K": "K (components)", "D": "D (features)", "P": "P (frames)"}[key])
        ax.set_ylabel("time per EM iteration (ms)")
        ax.set_xticks(s["x"])
        ax.set_xticklabels([f"{v:g}" for v in s["x"]], fontsize=8)
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_title(s["what"].replace(", ", "\n", 1), fontsize=9)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(f"EM scaling, one thread ({load_average()})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------- main
def machine() -> dict:
    import sklearn

    return {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
            "load": load_average(), "torch": torch.__version__, "numpy": np.__version__,
            "sklearn": sklearn.__version__, "threads": torch.get_num_threads(),
            "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def table(rows: list, mach: dict) -> str:
    lines = ["# torch_tpgmm benchmarks (`python bench/run_all.py`)", "",
             f"{mach['platform']}, {mach['cpus']} CPUs, {mach['load']}; torch {mach['torch']}, numpy "
             f"{mach['numpy']}, scikit-learn {mach['sklearn']}; one thread; {mach['date']}.", "",
             "| benchmark | ours | peer | peer time | ours / peer |", "|---|---|---|---|---|"]
    for r in rows:
        ratio = "" if r.get("ratio") is None else f"{r['ratio']:.3f}"
        peer_t = "" if r.get("peer") is None else r["peer"]
        lines.append(f"| {r['name']} | {r['ours']} | {r.get('peer_name', '')} | {peer_t} | {ratio} |")
    return "\n".join(lines) + "\n"


def _ms(s: float) -> str:
    return f"{s * 1e3:.3f} ms"


def run(quick: bool, repeats: int, out: Path) -> dict:
    """Every row and the scaling plots; writes ``run_all.md``, ``run_all.json``, ``scaling.png``."""
    import warnings

    warnings.simplefilter("ignore")      # short fits on purpose: ConvergenceWarning, sklearn's too
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    g = gmm_iteration(2000 if quick else 5000, 3, 10, repeats)
    rows.append({"name": f"GMM EM iteration (N = {g['N']}, D = 3, K = 10, full)", "ours": _ms(g["ours_s"]),
                 "peer_name": "scikit-learn GaussianMixture", "peer": _ms(g["peer_s"]),
                 "ratio": g["ours_s"] / g["peer_s"]})
    m = gmr_queries(1000, 10, repeats)
    rows.append({"name": "GMR of 1000 queries, no autograd (K = 10, 1 input, 2 outputs)", "ours": _ms(m["ours_s"]),
                 "peer_name": "gmr GMM.predict (mean only)", "peer": _ms(m["peer_s"]),
                 "ratio": m["ours_s"] / m["peer_s"], "target": "<= 0.2"})
    rows.append({"name": "GMR as above, parameters changed before every call (memo cleared)",
                 "ours": _ms(m["ours_nomemo_s"]), "peer_name": "gmr GMM.predict (mean only)", "peer": _ms(m["peer_s"]),
                 "ratio": m["ours_nomemo_s"] / m["peer_s"]})
    t = tpgmm_iteration(4, repeats, T=50 if quick else 200)
    rows.append({"name": f"TP-GMM EM iteration (P = 4 moving frames, N = {t['N']}, K = 6)", "ours": _ms(t["ours_s"]),
                 "peer_name": "NumPy transcription (3.4)-(3.7)", "peer": _ms(t["peer_s"]),
                 "ratio": t["ours_s"] / t["peer_s"]})
    # in --quick the two scripts are skipped: their own --tiny smoke runs cover them, and each spawns
    # processes (the table then says so)
    dist = {"error": "skipped in --quick (run bench/bench_distributed.py)"} if quick else \
        _script_rows("bench_distributed.py", [], 1800)
    if dist is not None:
        if "error" in dist:
            rows.append({"name": "data-parallel EM (2 gloo processes vs 1)", "ours": dist["error"]})
        else:
            rows.append({"name": f"data-parallel GMM EM, 2 gloo processes (N = {dist['points']}, 20 iterations)",
                         "ours": f"{np.median(dist['two_processes']):.3f} s", "peer_name": "1 process",
                         "peer": f"{np.median(dist['one_process']):.3f} s", "ratio": dist["ratio"], "raw": dist})
    stream = {"error": "skipped in --quick (run bench/bench_streaming.py)"} if quick else \
        _script_rows("bench_streaming.py", [], 3600)
    if stream is not None:
        if "error" in stream:
            rows.append({"name": "streaming EM", "ours": stream["error"]})
        else:
            em = stream["passes"][-(stream["n_iter"] + 1):]     # the EM iterations' passes (bench_streaming.py)
            rows.append({"name": f"streaming GMM EM from .npy shards (N = {stream['points']}, D = "
                                 f"{stream['features']}, K = {stream['components']})",
                         "ours": f"{np.median(em):.2f} s per pass, peak RSS {stream['peak_rss_mb']:.0f} MB",
                         "raw": stream})
    many = _script_rows("bench_batch.py", ["--tiny"] if quick else [], 1800)
    if many is not None:
        if "error" in many:
            rows.append({"name": "many skills at once (TPGMM batch_shape=(B,))", "ours": many["error"]})
        else:
            m_ = many["median_s"]
            what = (f"{many['skills']} skills ({many['demos']} demos x {many['steps']} steps, P = 2, K = 4)")
            rows.append({"name": f"TP-GMM fit of {what}, {many['iterations']} iterations, one batched call",
                         "ours": f"{m_['fit_batch']:.3f} s", "peer_name": f"loop of {many['skills']} fits (ours)",
                         "peer": f"{m_['fit_loop']:.3f} s", "ratio": m_["fit_batch"] / m_["fit_loop"], "raw": many})
            rows.append({"name": f"TP-GMR + spring-damper rollout of {many['steps']} steps for {what}, one call",
                         "ours": _ms(m_["roll_batch"]), "peer_name": f"loop of {many['skills']} rollouts (ours)",
                         "peer": _ms(m_["roll_loop"]), "ratio": m_["roll_batch"] / m_["roll_loop"]})
    scal = scaling(quick, repeats)
    for key, s in scal.items():
        rows.append({"name": f"scaling in {key}: {s['what']}", "ours": f"slope {s['slope_ours']:.2f}",
                     "peer_name": s.get("peer_name", ""),
                     "peer": f"slope {s['slope_peer']:.2f}" if "slope_peer" in s else None})
    mach = machine()
    result = {"machine": mach, "rows": rows, "scaling": scal, "quick": quick, "repeats": repeats}
    (out / "run_all.json").write_text(json.dumps(result, indent=1))
    (out / "run_all.md").write_text(table(rows, mach))
    plot_scaling(scal, out / "scaling.png")
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (seconds): the CI smoke run")
    ap.add_argument("--tiny", action="store_true", help="the same as --quick")
    ap.add_argument("--repeats", type=int, default=None, help="runs per timing (median); default 5 (quick: 2)")
    ap.add_argument("--threads", type=int, default=1, help="BLAS / OpenMP threads (set before numpy is imported)")
    ap.add_argument("--out", default=None, help="output folder (default bench/results; quick: a temporary one)")
    a = ap.parse_args(argv)
    quick = a.quick or a.tiny
    repeats = a.repeats or (2 if quick else 5)
    if a.out is None and quick:
        import tempfile

        out = Path(tempfile.mkdtemp(prefix="run_all_"))
    else:
        out = Path(a.out) if a.out else HERE / "results"
    res = run(quick, repeats, out)
    print((out / "run_all.md").read_text())
    print(f"written to {out}")
    return 0 if res["rows"] else 1


if __name__ == "__main__":
    sys.exit(main())
