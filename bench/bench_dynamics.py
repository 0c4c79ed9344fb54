"""Benchmark of issue 6 items 4 and 6: DMP-GPR against movement-primitives + scikit-learn, and
closed-loop spring-damper rollouts (3.15) batched over rollouts against a NumPy loop.

1. DMP-GPR (Table 2.1) on the same demonstrations (a 2-D reaching family, M demos, T steps,
   25 basis functions per dimension): ours ``DMPGPR.fit`` / ``reproduce`` vs the same
   pipeline built from ``movement_primitives.dmp.DMP.imitate`` per demonstration,
   ``sklearn.gaussian_process.GaussianProcessRegressor`` (SE kernel + white noise,
   marginal likelihood) and ``DMP.open_loop`` (RK4 in Cython). The DMP formulations differ
   (phase, basis, integrator), so the two reproductions are compared to the ground truth,
   not to each other.
2. The statistical dynamical system: one rollout of T steps for R = 1, 64, 1024 rollouts
   (a pushed single hand, TP-GMM on [t, y] with box and torso frames): ours
   ``SpringDamperSystem.rollout`` (one batched TP-GMR, then the closed loop batched over
   rollouts) vs a NumPy loop over rollouts and steps on the same attractors and stiffness
   (``SpringDamperSystem.integrate``, the integration only: no PyPI package implements
   TP-GMM spring-damper systems); the whole rollout (TP-GMR included) is shown beside it.
   Also the bimanual closed loop (TP-GMR of both hands at every step).

Medians of several runs after a warm-up, absolute times, ratio ours/theirs; one thread.

    python bench/bench_dynamics.py [--tiny] [--repeats 5]
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import median_time  # noqa: E402

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import math  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import torch_tpgmm as tg  # noqa: E402
from torch_tpgmm.baselines import DMPGPR  # noqa: E402
from torch_tpgmm.datasets.bimanual import clapping_task  # noqa: E402
from torch_tpgmm.dynamics import BimanualSystem, SpringDamperSystem, push  # noqa: E402


def reaching(q: float, T: int, dt: float):
    t = torch.linspace(0, 1, T, dtype=torch.float64)
    s = 10 * t**3 - 15 * t**4 + 6 * t**5
    g = torch.tensor([1.0, 0.2], dtype=torch.float64) + q * torch.tensor([0.2, 0.6], dtype=torch.float64)
    y = g * s[:, None] + 0.3 * q * (torch.sin(math.pi * t) ** 2)[:, None] * torch.tensor([-0.5, 1.0], dtype=torch.float64)
    b = torch.zeros(2, 2, dtype=torch.float64)
    b[1] = g
    return y, torch.eye(2, dtype=torch.float64).expand(2, 2, 2), b


def bench_dmp_gpr(M: int, T: int, repeats: int) -> None:
    from movement_primitives.dmp import DMP as MPDMP
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel
    import warnings

    warnings.filterwarnings("ignore", module="sklearn")

    dt, N = 0.01, 25
    qs = torch.linspace(0, 1, M, dtype=torch.float64)
    parts = [reaching(float(q), T, dt) for q in qs]
    X = torch.cat([p[0] for p in parts])
    frames = tg.Frames(torch.cat([p[1].expand(T, 2, 2, 2) for p in parts]), torch.cat([p[2].expand(T, 2, 2) for p in parts]))
    q_new = 0.37
    y_true, A_new, b_new = reaching(q_new, T, dt)
    fr_new = tg.Frames(A_new, b_new)

    ours = {}

    def fit_ours():
        ours["m"] = DMPGPR(2, 2, n_basis=N, gp_steps=50).fit(X, frames, lengths=[T] * M, dt=dt)

    def rep_ours():
        with torch.no_grad():
            ours["y"] = ours["m"].rollout(fr_new, T, dt)

    tt = np.linspace(0, (T - 1) * dt, T)
    Q = qs.numpy()[:, None]
    theirs = {}

    def fit_theirs():
        thetas = []
        for y, _, _ in parts:
            d = MPDMP(2, execution_time=(T - 1) * dt, dt=dt, n_weights_per_dim=N)
            d.imitate(tt, y.numpy())
            thetas.append(np.concatenate([d.get_weights(), y[-1].numpy(), y[0].numpy()]))
        kernel = ConstantKernel() * RBF() + WhiteKernel(1e-4)
        theirs["gp"] = GaussianProcessRegressor(kernel, normalize_y=True).fit(Q, np.stack(thetas))

    def rep_theirs():
        th = theirs["gp"].predict(np.array([[q_new]]))[0]
        d = MPDMP(2, execution_time=(T - 1) * dt, dt=dt, n_weights_per_dim=N)
        d.set_weights(th[: 2 * N])
        d.configure(start_y=th[2 * N + 2:], goal_y=th[2 * N:2 * N + 2])
        theirs["y"] = d.open_loop()[1]

    tf_o, tf_t = median_time(fit_ours, repeats), median_time(fit_theirs, repeats)
    tr_o, tr_t = median_time(rep_ours, repeats), median_time(rep_theirs, repeats)
    e_o = float((ours["y"] - y_true).pow(2).sum(-1).mean().sqrt())
    e_t = float(np.sqrt(((theirs["y"][:T] - y_true.numpy()) ** 2).sum(-1).mean()))
    print(f"\nDMP-GPR, M={M} demos x T={T} steps, N={N} bases/dim, new q={q_new}")
    print("| step | ours (ms) | mp + sklearn (ms) | ratio ours/theirs |\n|---|---|---|---|")
    print(f"| fit (DMP per demo + GP marginal likelihood) | {1e3 * tf_o:.1f} | {1e3 * tf_t:.1f} | {tf_o / tf_t:.2f} |")
    print(f"| reproduce (GP mean + DMP rollout) | {1e3 * tr_o:.2f} | {1e3 * tr_t:.2f} | {tr_o / tr_t:.2f} |")
    print(f"RMS error to the true trajectory at q={q_new}: ours {e_o:.4f}, mp + sklearn {e_t:.4f}")


def bench_rollouts(Rs, T: int, repeats: int) -> None:
    demo = clapping_task(n_demos=5, n_steps=T, random_state=0)
    M = demo.n_demos
    t = demo.t.expand(M, T).reshape(-1, 1)
    fx = demo.fixed_frames()
    flat = tg.Frames(fx.A.reshape(M * T, 2, 3, 3), fx.b.reshape(M * T, 2, 3))
    solo = SpringDamperSystem.from_demonstrations(t, demo.x_left.reshape(-1, 2), flat, lengths=demo.lengths,
                                                  dt=demo.dt, n_components=8)
    bi = BimanualSystem.from_demonstrations(t, demo.x_left.reshape(-1, 2), demo.x_right.reshape(-1, 2), flat,
                                            lengths=demo.lengths, dt=demo.dt, n_components=8)
    fr = fx[1]
    dt = demo.dt
    print(f"\nclosed-loop rollouts of T={T} steps (dt={dt}), single hand (box + torso frames, K=8)")
    print("| R rollouts | integration: ours (ms) | NumPy loop (ms) | ratio ours/NumPy | whole rollout incl. TP-GMR: ours (ms) "
          "| us/step/rollout | bimanual closed loop: ours (ms) |\n|---|---|---|---|---|---|---|")
    for R in Rs:
        g = torch.Generator().manual_seed(R)
        U = push(T, dt, 0.3 * T * dt, 0.1, 8 * torch.randn(R, 2, generator=g, dtype=torch.float64), dtype=torch.float64)
        x0 = demo.x_left[:, 0].mean(0).expand(R, 2).contiguous()

        def ours():
            with torch.no_grad():
                return solo.rollout(T, dt, fr, x0=x0, perturbation=U)

        with torch.no_grad():
            ref = ours()
            y_hat, K = ref.attractor.numpy(), ref.stiffness.numpy()
        Un, X0, kV = U.numpy(), x0.numpy(), solo.kV

        def numpy_loop():
            out = np.empty((R, T, 2))
            for r in range(R):
                x, v = X0[r].copy(), np.zeros(2)
                for n in range(T):
                    out[r, n] = x
                    a = K[n] @ (y_hat[n] - x) - kV * v + Un[r, n]
                    v = v + dt * a
                    x = x + dt * v
            return out

        assert np.allclose(numpy_loop(), ref.x.numpy(), atol=1e-9)
        ya, Ka = ref.attractor, ref.stiffness

        def ours_loop():
            with torch.no_grad():
                return solo.integrate(ya, Ka, dt, x0=x0, perturbation=U)

        to = median_time(ours_loop, repeats)
        tr = median_time(ours, repeats)
        tn = median_time(numpy_loop, max(1, repeats // 2) if R > 64 else repeats)
        x0r = demo.x_right[:, 0].mean(0).expand(R, 2).contiguous()

        def bimanual():
            with torch.no_grad():
                return bi.rollout(T, dt, fr, x0_left=x0, x0_right=x0r, perturbation_right=U)

        tb = median_time(bimanual, max(1, repeats // 2))
        print(f"| {R} | {1e3 * to:.1f} | {1e3 * tn:.1f} | {to / tn:.3f} | {1e3 * tr:.1f} | {1e6 * tr / (T * R):.2f} "
              f"| {1e3 * tb:.1f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run (seconds)")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"load average: {os.getloadavg()[0]:.1f} (shared CPU: all times grow with it)")
    if args.tiny:
        bench_dmp_gpr(M=3, T=60, repeats=1)
        bench_rollouts([1, 8], T=40, repeats=1)
    else:
        bench_dmp_gpr(M=8, T=200, repeats=args.repeats)
        bench_rollouts([1, 64, 1024], T=200, repeats=args.repeats)
    return 0


if __name__ == "__main__":
    sys.exit(main())
