"""Benchmark of issue 3: TP-GMM EM with moving frames, against a NumPy (3.4)-(3.7); TP-GMR.

    python bench/bench_tpgmm.py            # the issue's settings
    python bench/bench_tpgmm.py --tiny     # smoke run (seconds)
    python bench/bench_tpgmm.py --profile  # also where the time goes (torch.profiler)

(a) EM ms/iteration on ``tpgmm-v1.1/Data2.mat`` (4 demos x 200, D = 3: time and the
    virtual attractor), frames given per datapoint from ``s(m).p(j, t).A/.b`` (P = 2), i.e.
    "moving at every step" for the algorithm, K = 3, thesis E-step. Anchor (issue 3): the
    MATLAB release takes ~1.9 s/iteration under Octave; target <= 0.5 ms. If the fixture
    is absent, data of the same shape are synthesised.
(b) 6 demos x 200, frames moving at every step, P = 4, D = 5 (t, x1, x2, x3, angle);
    frames ``A = blockdiag(1, R, 1)``, ``b = (0, p, alpha)`` (4.2.1, ``Frames.from_poses``
    with ``trailing=alpha``), K = 6: ours vs ``bench/numpy_tpgmm.py`` from the same
    initial responsibilities (parameters checked equal); target ratio ours/theirs <= 1/5.
(c) TP-GMR for a 1000-step reproduction with frames changing every step (P = 4, K = 6,
    D = 5; t -> (x1, x2, x3, angle)): one batched call (target <= 5 ms) and one control
    step (one time step, new frames; target <= 0.3 ms).

EM time per iteration is ``(fit with n + n0 iterations - fit with n0 iterations) / n``
(``tol = 0``; n = 200 for (a), 30 for (b)), i.e. the cost of one more E+M step without the fit's fixed costs; the
fixed costs (checks, projection, init) are printed too. Every time is the median of
``--repeats`` runs. float64, CPU, ``torch.set_num_threads(--threads)`` (default 1: the
machine's 2 cores are shared), the same limit for NumPy's BLAS (threadpoolctl).
"""
from __future__ import annotations

import argparse
import math
import warnings
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import numpy_tpgmm  # noqa: E402
from torch_tpgmm.mixtures import initialisation as initialisers  # noqa: E402
from torch_tpgmm.mixtures.frames import Frames  # noqa: E402
from torch_tpgmm.mixtures.tpgmm import TPGMM  # noqa: E402
from torch_tpgmm.exceptions import ConvergenceWarning  # noqa: E402

# timings run a fixed number of iterations: reaching max_iter is intended
warnings.simplefilter("ignore", ConvergenceWarning)

F64 = torch.float64


def fixtures_dir() -> Path | None:
    import os

    env = os.environ.get("TORCH_TPGMM_FIXTURES")
    for c in ([Path(env)] if env else []) + [ROOT / "tests" / "data"]:
        if c.is_dir():
            return c
    return None


CLOCK = {"clock": "wall"}


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    """Median over ``repeats`` runs of wall time (``--clock wall``) or of this process's CPU
    time (``--clock cpu``: less sensitive to other processes on shared cores)."""
    timer = time.process_time if CLOCK["clock"] == "cpu" else time.perf_counter
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t0 = timer()
        fn()
        ts.append(timer() - t0)
    return statistics.median(ts)


# ---------------------------------------------------------------- data
def load_data2(n_demos: int | None = None):
    """Data2.mat: X (N, 3), per-datapoint frames (N, 2), lengths; or a synthetic stand-in."""
    d = fixtures_dir()
    path = d / "tpgmm-v1.1" / "Data2.mat" if d else None
    if path is None or not path.exists():
        return synthetic_data2(n_demos or 4) + ("synthetic (fixture absent)",)
    import scipy.io

    s = scipy.io.loadmat(str(path))["s"][0]
    s = s[: n_demos or len(s)]
    X, A, b = [], [], []
    for m in range(len(s)):
        X.append(np.asarray(s[m]["Data"], dtype=np.float64).T)  # (200, 3)
        p = s[m]["p"]  # (P, T)
        A.append(np.stack([[p[j, t]["A"] for j in range(p.shape[0])] for t in range(p.shape[1])]))
        b.append(np.stack([[p[j, t]["b"][:, 0] for j in range(p.shape[0])] for t in range(p.shape[1])]))
    X = torch.from_numpy(np.concatenate(X))
    fr = Frames(torch.from_numpy(np.concatenate(A).astype(np.float64)), torch.from_numpy(np.concatenate(b).astype(np.float64)))
    return X, fr, [200] * len(s), "tpgmm-v1.1/Data2.mat"


def synthetic_data2(n_demos: int):
    """Same shape as Data2: (t, x1, x2), 2 frames A = blockdiag(1, 0.3162 R), per datapoint."""
    from torch_tpgmm.datasets.synthetic import reaching_task

    task = reaching_task(n_demos=n_demos, n_steps=200, moving=True)
    fr = task.frames
    A = fr.A.clone()
    A[..., 1:, 1:] *= 0.3162
    return task.X, Frames(A, fr.b), task.lengths


def rotation_z(alpha: torch.Tensor) -> torch.Tensor:
    c, s = alpha.cos(), alpha.sin()
    z, o = torch.zeros_like(c), torch.ones_like(c)
    return torch.stack([torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)], -2)


def sweeping_task(n_demos: int = 6, n_steps: int = 200, seed: int = 0):
    """A dust-sweeping-like task (4.2): D = 5 (t, x1, x2, x3, angle), P = 4 frames moving at every step.

    Frame 0 is the fixed robot frame; frames 1-3 (dust pan, two dust spots) drift and turn
    during each demonstration. The movement passes through frames 3, 2, 1 at t = 0.3, 0.6,
    0.95 along each frame's x-axis with the broom angle of that frame.
    Returns X (n_demos * n_steps, 5), frames (N, 4) from ``Frames.from_poses(..., trailing=alpha)``, lengths.
    """
    g = torch.Generator().manual_seed(seed)
    M, T = n_demos, n_steps
    t = torch.linspace(0, 1, T, dtype=F64)
    p0 = torch.stack([torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.5, 0.5, 0.1]),
                      torch.tensor([0.2, 0.4, 0.05]), torch.tensor([0.4, 0.1, 0.05])]).to(F64)  # (4, 3)
    pos = p0 + 0.1 * torch.rand(M, 1, 4, 3, generator=g, dtype=F64) + 0.05 * t.view(1, T, 1, 1) * torch.randn(
        M, 1, 4, 3, generator=g, dtype=F64)
    pos[:, :, 0] = 0.0
    alpha = 0.5 * torch.randn(M, 1, 4, generator=g, dtype=F64) + 0.3 * t.view(1, T, 1) * torch.randn(
        M, 1, 4, generator=g, dtype=F64)
    alpha[:, :, 0] = 0.0
    pos, alpha = pos.expand(M, T, 4, 3), alpha.expand(M, T, 4)
    frames = Frames.from_poses(pos, rotation_z(alpha), trailing=alpha)  # (M, T, 4) A = blockdiag(1, R, 1)
    tk = torch.tensor([0.0, 0.95, 0.6, 0.3], dtype=F64)
    local = torch.zeros(T, 4, 5, dtype=F64)
    local[..., 0] = t[:, None]
    local[..., 1] = 0.6 * (t[:, None] - tk)  # along each frame's x-axis
    glob = (frames.A @ local.unsqueeze(-1)).squeeze(-1) + frames.b  # (M, T, 4, 5)
    w = torch.softmax(-0.5 * ((t[:, None] - tk) / 0.1) ** 2, -1)  # (T, 4)
    X = (w[None, ..., None] * glob).sum(-2)
    X[..., 1:] += 0.003 * torch.randn(M, T, 4, generator=g, dtype=F64)
    N = M * T
    return X.reshape(N, 5), Frames(frames.A.reshape(N, 4, 5, 5), frames.b.reshape(N, 4, 5)), [T] * M


# ---------------------------------------------------------------- timing helpers
def em_ms_per_iter(X, fr, lengths, K, n, n0, repeats, e_step="thesis"):
    P, D = fr.n_frames, fr.n_features

    def run(k):
        return lambda: TPGMM(K, P, D, dtype=F64).fit(X, fr, lengths=lengths, max_iter=k, tol=0, e_step=e_step,
                                                           n_iter_no_change=k + 1)  # all k iterations

    t_long = median_time(run(n0 + n), repeats)
    t_short = median_time(run(n0), repeats)
    return 1e3 * (t_long - t_short) / n, 1e3 * t_short


def numpy_ms_per_iter(X, fr, lengths, K, n, n0, repeats):
    Xn, A, b = X.numpy(), fr.A.numpy(), fr.b.numpy()
    R = initialisers.kbins(X.shape[0], K, lengths=lengths, dtype=F64).numpy()
    t_long = median_time(lambda: numpy_tpgmm.fit(Xn, A, b, R, n0 + n), repeats)
    t_short = median_time(lambda: numpy_tpgmm.fit(Xn, A, b, R, n0), repeats)
    return 1e3 * (t_long - t_short) / n


def check_same_parameters(X, fr, lengths, K, n_iter=10):
    R = initialisers.kbins(X.shape[0], K, lengths=lengths, dtype=F64).numpy()
    tp = TPGMM(K, fr.n_frames, fr.n_features, dtype=F64).fit(X, fr, lengths=lengths, max_iter=n_iter, tol=0)
    # the fit keeps its best iterate: the reference after as many M-steps
    best = int(tp.log_likelihood_history_.argmax())
    (pi, mu, sig), _ = numpy_tpgmm.fit(X.numpy(), fr.A.numpy(), fr.b.numpy(), R, best)
    return max(float(np.abs(pi - tp.weights.detach().numpy()).max()),
               float(np.abs(mu - tp.means.detach().numpy()).max()),
               float(np.abs(sig - tp.covariances.detach().numpy()).max()))


def profile(label, fn, rows=12):
    from torch.profiler import ProfilerActivity, profile as tprofile

    fn()
    with tprofile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    print(f"\n--- profile: {label}")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows))


# ---------------------------------------------------------------- main
def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tiny", action="store_true", help="smoke run: few iterations, small data")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="wall time, or process CPU time (robust to load from other processes)")
    args = ap.parse_args(argv)
    CLOCK["clock"] = args.clock
    torch.set_num_threads(args.threads)
    try:  # the same thread budget for NumPy's BLAS (OpenBLAS uses every core by default)
        import threadpoolctl

        threadpoolctl.threadpool_limits(args.threads)
    except ImportError:
        pass
    tiny = args.tiny
    repeats = args.repeats or (2 if tiny else 7)
    n, n0 = (3, 1) if tiny else (30, 2)
    n_a = 3 if tiny else 200  # (a): 0.5 ms/iteration is ~1/10 of a fit's fixed cost; 200 iterations resolve it
    print(f"torch {torch.__version__}, numpy {np.__version__}, threads={torch.get_num_threads()} (torch and NumPy's BLAS), float64, "
          f"{args.clock} clock, median of {repeats} runs{' (--tiny)' if tiny else ''}")
    try:
        import os

        print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    except (AttributeError, OSError):
        pass

    # (a) Data2
    X, fr, lengths, source = load_data2(1 if tiny else None)
    ms, fixed = em_ms_per_iter(X, fr, lengths, 3, n_a, n0, repeats)
    ms_t, _ = em_ms_per_iter(X, fr, lengths, 3, n_a, n0, repeats, e_step="tensor")
    print(f"\n(a) EM on {source}: N={X.shape[0]}, P={fr.n_frames}, K=3, D={fr.n_features}, frames per datapoint")
    print(f"    thesis E-step: {ms:.3f} ms/iteration (target <= 0.5; Octave release ~1900)  "
          f"[fixed cost of a fit with {n0} iterations: {fixed:.2f} ms]")
    print(f"    tensor E-step: {ms_t:.3f} ms/iteration")
    # (b) P = 4, D = 5 against NumPy
    X5, fr5, L5 = sweeping_task(2 if tiny else 6, 50 if tiny else 200)
    err = check_same_parameters(X5, fr5, L5, 6, n_iter=3 if tiny else 10)
    ours, _ = em_ms_per_iter(X5, fr5, L5, 6, n, n0, repeats)
    theirs = numpy_ms_per_iter(X5, fr5, L5, 6, max(2, n // 3), n0, repeats)
    print(f"\n(b) EM, {len(L5)} demos x {L5[0]}, P=4, D=5, K=6, frames moving at every step "
          f"(same parameters as NumPy: max |diff| {err:.1e})")
    print(f"    ours {ours:.3f} ms/iteration, NumPy (3.4)-(3.7) {theirs:.3f} ms/iteration, "
          f"ratio ours/theirs {ours / theirs:.3f} (target <= 0.2)")
    if err > 1e-8:
        raise SystemExit(f"parameters differ from the NumPy reference by {err:.2e}")
    # (c) TP-GMR
    tp = TPGMM(6, 4, 5, dtype=F64).fit(X5, fr5, lengths=L5, max_iter=5 if tiny else 50)
    Tn = 100 if tiny else 1000
    Xr, frr, _ = sweeping_task(1, Tn, seed=7)
    t = Xr[:, :1]
    out = [1, 2, 3, 4]
    with torch.no_grad():
        t_batch = median_time(lambda: tp.regress(t, frr, [0], out), repeats * 3)
        one_fr, one_t = frr[Tn // 2 : Tn // 2 + 1], t[Tn // 2 : Tn // 2 + 1]
        t_one = median_time(lambda: tp.regress(one_t, one_fr, [0], out), repeats * 30, warmup=5)
    with torch.enable_grad():
        t_grad = median_time(lambda: tp.regress(t, frr, [0], out)[0].sum().backward(), repeats)
    print(f"\n(c) TP-GMR, P=4, K=6, D=5, t -> (x, angle), frames changing every step")
    print(f"    {Tn}-step reproduction, one batched call: {1e3 * t_batch:.3f} ms (target <= 5)")
    print(f"    one control step (1 time step, new frames): {1e3 * t_one:.3f} ms (target <= 0.3)")
    print(f"    {Tn}-step reproduction with backward (autograd on): {1e3 * t_grad:.3f} ms")

    if args.profile:
        profile("EM, Data2 (a), 10 iterations, thesis E-step",
                lambda: TPGMM(3, fr.n_frames, fr.n_features, dtype=F64).fit(X, fr, lengths=lengths, max_iter=10, tol=0, n_iter_no_change=11))
        profile("EM, (b) P=4 D=5 K=6, 10 iterations",
                lambda: TPGMM(6, 4, 5, dtype=F64).fit(X5, fr5, lengths=L5, max_iter=10, tol=0, n_iter_no_change=11))
        with torch.no_grad():
            profile(f"TP-GMR {Tn} steps", lambda: tp.regress(t, frr, [0], out))
            profile("TP-GMR one step", lambda: [tp.regress(one_t, one_fr, [0], out) for _ in range(100)])


if __name__ == "__main__":
    main()
