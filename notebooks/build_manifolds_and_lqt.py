"""Build notebooks/manifolds_and_lqt.ipynb with nbformat (and optionally execute it).

    python notebooks/build_manifolds_and_lqt.py            # write the notebook
    python notebooks/build_manifolds_and_lqt.py --execute  # write and run it with nbclient
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import nbformat as nbf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _nbbuild import notebook, write_and_run  # noqa: E402

OUT = HERE / "manifolds_and_lqt.ipynb"

cells = [
    ("md", """# Orientations on the sphere, and linear quadratic tracking of a TP-GMR

Two additions beyond the thesis (`docs/manifolds_and_control.md` has the equations and references):

1. **`tg.manifolds`**: Gaussians and Gaussian mixtures on Riemannian manifolds (Zeestraten et al.,
   RA-L 2017): unit quaternions `(w, x, y, z)` on `Sphere3()`, where `q` and `-q` are the same
   orientation, products with Euclidean factors (`Product(Euclidean(1), Sphere3())`: time and
   orientation), EM in tangent spaces, GMR with parallel transport.
2. **`tg.control`**: linear quadratic tracking (LQT) of a TP-GMR's means and precisions by a
   double integrator, in closed (batch) and recursive (Riccati) form, with the time-varying
   feedback gains of the optimal controller."""),
    ("code", """import math
import time
import torch
import matplotlib.pyplot as plt
import torch_tpgmm as tg
from torch_tpgmm.manifolds import Euclidean, Product, Sphere3, quaternion as Q
from torch_tpgmm.manifolds import gaussian as MG
from torch_tpgmm.plotting import plot_gmm_ellipses

torch.set_num_threads(1)
S3 = Sphere3()
deg = 180 / math.pi
t_start = time.perf_counter()"""),
    ("md", """## A mixture of orientations
Three clusters of orientations, each drawn as `Exp_mu(L eps)` from a known mean `mu` and a
known tangent covariance (body-frame coordinates; the tangent norm is half the rotation
angle). Half of the quaternions have their sign flipped: the same orientations, another
representative. `RiemannianGMM` is fitted by EM in the tangent spaces (k-means on the
sign-invariant embedding `vec(q q^T)` to start, the best of 3 restarts)."""),
    ("code", """g = torch.Generator().manual_seed(0)
true_means = Q.canonical(S3.project(torch.randn(3, 4, generator=g, dtype=torch.float64)))
true_covs = torch.stack([torch.diag(torch.tensor(v, dtype=torch.float64)) for v in
                         ([0.010, 0.020, 0.005], [0.030, 0.010, 0.010], [0.005, 0.008, 0.020])])
X = torch.cat([MG.sample(S3, true_means[k], true_covs[k], 300, g) for k in range(3)])
labels = torch.arange(3).repeat_interleave(300)
flip = torch.rand(len(X), 1, generator=g, dtype=torch.float64) < 0.5
X = torch.where(flip, -X, X)
print(f"{len(X)} quaternions, {int(flip.sum())} with the sign flipped")

t0 = time.perf_counter()
gmm = tg.RiemannianGMM(3, S3, init="kmeans", n_init=3, random_state=0, dtype=torch.float64).fit(X)
print(f"EM: {gmm.n_iter_} iterations, converged {gmm.converged_}, {time.perf_counter() - t0:.2f} s, "
      f"mean log-likelihood {gmm.score(X):.3f}")
with torch.no_grad():
    means, covs, w = gmm.means, gmm.covariances, gmm.weights
    match = S3.distance(means.unsqueeze(1), true_means).argmin(0)       # estimated component of each cluster
    for k in range(3):
        j = int(match[k])
        angle = 2 * float(S3.distance(means[j], true_means[k])) * deg   # rotation angle between the two
        rel = float((covs[j] - true_covs[k]).norm() / true_covs[k].norm())
        print(f"cluster {k}: weight {float(w[j]):.3f} (true 1/3), mean off by {angle:.2f} deg, "
              f"covariance relative error {100 * rel:.1f} %")
    flipped_same = torch.allclose(gmm.log_prob(X), gmm.log_prob(-X), atol=1e-12)
print("log-density the same for q and -q:", bool(flipped_same))"""),
    ("md", """**The fit.** Left: the body x-axis `R(q) e_x` of every orientation on the unit sphere,
coloured by the most responsible component (the sign of `q` does not change `R(q)`). Right:
each orientation in the tangent space of its component's mean, as a rotation vector
`2 Log_mu(q)` in degrees (first two coordinates), with the fitted 2-sigma ellipses (the
tangent covariances, scaled the same way)."""),
    ("code", """with torch.no_grad():
    resp = gmm.predict_proba(X).argmax(-1)
    axis = Q.to_rotation_matrix(X)[..., :, 0]                            # body x-axis of each orientation
    fig = plt.figure(figsize=(11, 4.6))
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    for k in range(3):
        sel = resp == k
        ax3.scatter(*axis[sel].T.numpy(), s=4, color=f"C{k}", label=f"component {k} ({int(sel.sum())} points)")
    ax3.set_xlabel("x (unit vector)"); ax3.set_ylabel("y (unit vector)"); ax3.set_zlabel("z (unit vector)")
    ax3.set_box_aspect((1, 1, 1))
    ax3.set_title("body x-axis of each orientation")
    ax3.legend(loc="upper left", fontsize=8)
    ax = fig.add_subplot(1, 2, 2)
    for k in range(3):
        sel = resp == k
        r = 2 * S3.log(X[sel], means[k]) * deg                          # rotation vectors at the mean, deg
        ax.plot(r[:, 0], r[:, 1], ".", ms=3, color=f"C{k}", alpha=0.5, label=f"component {k}: data")
        plot_gmm_ellipses(ax, torch.zeros(1, 3), (4 * deg ** 2) * covs[k:k + 1], dims=(0, 1), n_std=2,
                          color=f"C{k}", alpha=0.25, label=f"component {k}: 2-sigma")
    ax.set_xlabel("rotation vector at the mean, x (deg)"); ax.set_ylabel("rotation vector at the mean, y (deg)")
    ax.set_title("tangent spaces of the three means")
    ax.set_aspect("equal"); ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()"""),
    ("md", """## GMR from time to orientation
Five demonstrations of an orientation trajectory over 2 s (a rotation about a fixed axis
plus noise), on `Product(Euclidean(1), Sphere3())`. GMR on the manifold: the weights from the
time marginals, each component's conditional by the iterative estimate in the tangent space
of the current output, their `h`-weighted Karcher mean, and the covariance from the
conditionals parallel-transported to it. Shown as rotation vectors `2 Log_{q_0}(q)` relative
to the start `q_0` (degrees); the band is +-2 sigma of the GMR covariance transported to the
tangent space at `q_0`."""),
    ("code", """q0 = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
axis_angle = torch.tensor([0.5, -0.3, 0.8], dtype=torch.float64)     # half rotation vector at the end
T_demo, duration = 100, 2.0
tt = torch.linspace(0, duration, T_demo, dtype=torch.float64)
s = 0.5 - 0.5 * torch.cos(math.pi * tt / duration)                     # smooth time profile
demos = []
for m in range(5):
    wobble = 0.03 * torch.randn(1, 3, generator=g, dtype=torch.float64) * torch.sin(math.pi * tt / duration)[:, None]
    demos.append(torch.cat([tt[:, None], S3.exp(s[:, None] * axis_angle + wobble, q0)], -1))
Xt = torch.cat(demos)
M = Product(Euclidean(1), S3)
gmr_model = tg.RiemannianGMM(6, M, dtype=torch.float64).fit(Xt, lengths=[T_demo] * 5)
with torch.no_grad():
    mean, cov = gmr_model.regress(tt[:, None], [0], [1, 2, 3, 4])
    truth = S3.exp(s[:, None] * axis_angle, q0)
    print(f"GMR: {gmr_model.n_iter_} EM iterations; largest angle to the noise-free trajectory "
          f"{2 * float(S3.distance(mean, truth).max()) * deg:.2f} deg")
    R0 = S3.transport_matrix(mean, q0.expand_as(mean))                   # from the estimate to q0
    sd = 2 * torch.diagonal(R0 @ cov @ R0.transpose(-1, -2), dim1=-2, dim2=-1).sqrt() * deg
    r_mean = 2 * S3.log(mean, q0) * deg
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4), sharex=True)
    for c, name in enumerate("xyz"):
        ax = axes[c]
        for m, d in enumerate(demos):
            ax.plot(tt, 2 * S3.log(d[:, 1:], q0)[:, c] * deg, color="0.6", lw=0.8, label="demonstrations" if m == 0 else None)
        ax.plot(tt, r_mean[:, c], color="C3", lw=2, label="GMR mean")
        ax.fill_between(tt, r_mean[:, c] - 2 * sd[:, c], r_mean[:, c] + 2 * sd[:, c], color="C3", alpha=0.25,
                        label="+-2 sigma")
        ax.set_xlabel("time (s)"); ax.set_ylabel(f"rotation vector {name} (deg)")
        ax.set_title(f"orientation, {name} component")
    axes[0].legend(fontsize=8)
    fig.tight_layout()"""),
    ("md", """## Linear quadratic tracking of a TP-GMR
A TP-GMM of the built-in via-point task (three frames: robot, via, goal; coordinates read as
metres, the task's phase `t in [0, 1]` as a 2 s movement). In a new situation TP-GMR gives
per step a mean `p_t` and a covariance `Sigma_t`; `tg.control.reference_from_regression`
turns them into the LQT reference: `mu_t = [p_t, v_t]` with `v_t` the finite differences of
the means, `Q_t = blockdiag(Sigma_t^{-1}, Cov(v_t)^{-1})` (the velocity weight derived for
independent steps). LQT minimises
`sum_t (x_t - mu_t)^T Q_t (x_t - mu_t) + r sum_t |u_t|^2` for the double integrator
`x = [p, v]`, `u` an acceleration: it follows the reference tightly where the demonstrations
agree (the via point, the goal) and loosely elsewhere ("minimal intervention"). The robot
starts 4.2 cm off the reference; at 0.5 s, where the demonstrations vary, it is pushed (a
1 m/s velocity kick), and the Riccati gains `u_t = k_t - K_t x_t` bring it back by the via
point at 1 s. Both exact forms are run: the batch least squares over the whole control
sequence (a Cholesky solve of the normal equations plus one refinement step) and the
Riccati recursion whose gains drive the feedback loop."""),
    ("code", """from torch_tpgmm.datasets.via_points import via_point_task, via_point_ground_truth, sample_via_point_situations

task = via_point_task(n_demos=6, n_steps=100)
tp = tg.TPGMM(6, 3, 3, dtype=torch.float64).fit(task.X, task.frames, lengths=task.lengths)
situation = sample_via_point_situations(1, torch.Generator().manual_seed(7))
X_true, frames_new = via_point_ground_truth(situation, 100)
X_true, frames_new = X_true[0], frames_new[0]
phase = X_true[:, :1]                                                   # the model's input, t in [0, 1]
dt = duration / 99                                                      # seconds per step
mu, Qw = tg.control.reference_from_regression(tp, phase, [0], [1, 2], frames=frames_new, dt=dt)
with torch.no_grad():
    ref_mean, ref_cov = tp.regress(phase, frames_new, [0], [1, 2])
r = 1e-2                                                                # control cost (s^4/m^2; Q is in 1/m^2, s^2/m^2)
x0 = mu[0].detach() + torch.tensor([0.03, -0.03, 0.0, 0.0], dtype=torch.float64)  # 4.2 cm off, at rest
mu, Qw = mu.detach(), Qw.detach()
t0 = time.perf_counter(); x_ric, u_ric = tg.control.lqt(mu[1:], Qw[1:], x0, dt=dt, r=r); t_ric = time.perf_counter() - t0
t0 = time.perf_counter(); x_bat, u_bat = tg.control.lqt(mu[1:], Qw[1:], x0, dt=dt, r=r, method="batch"); t_bat = time.perf_counter() - t0
print(f"Riccati vs batch: max |x difference| {float((x_ric - x_bat).abs().max()):.2e} m, "
      f"max |u difference| {float((u_ric - u_bat).abs().max()):.2e} m/s^2 ({t_ric * 1e3:.1f} ms / {t_bat * 1e3:.1f} ms)")

gains = tg.control.lqt_gains(mu[1:], Qw[1:], dt=dt, r=r)
A, B = tg.control.double_integrator(2, dt, torch.float64)
x, xs, us = x0, [x0], []
for t in range(99):                                                      # closed loop with a push at mid-time
    u = gains.control(t, x)
    x = A @ x + B @ u
    if t == 24:                                                          # the push: at 0.5 s, where the demos vary
        x = x + torch.tensor([0.0, 0.0, 0.7, -0.7], dtype=torch.float64)
    xs.append(x); us.append(u)
x_push, u_push = torch.stack(xs), torch.stack(us)
via = situation["via_pos"][0]
for name, traj in [("reference", ref_mean), ("LQT plan", x_ric), ("feedback, pushed", x_push)]:
    print(f"{name:16s}: distance to the via point at 1 s: {100 * float((traj[50, :2] - via).norm()):.2f} cm, "
          f"to the goal at 2 s: {100 * float((traj[-1, :2] - situation['goal_pos'][0]).norm()):.2f} cm, "
          f"largest distance to the reference after 0.2 s: {100 * float((traj[10:, :2] - ref_mean[10:]).norm(dim=-1).max()):.2f} cm")
print(f"control effort sum |u|^2 dt: plan {float(u_ric.pow(2).sum() * dt):.2f}, pushed {float(u_push.pow(2).sum() * dt):.2f} m^2/s^3")"""),
    ("code", """time_s = torch.arange(100, dtype=torch.float64) * dt
fig = plt.figure(figsize=(12, 4.8))
ax = fig.add_subplot(1, 2, 1)
for m in range(task.n_demos):
    Xd = task.X.reshape(6, 100, 3)[m]
    ax.plot(Xd[:, 1], Xd[:, 2], color="0.75", lw=0.8, label="demonstrations (other situations)" if m == 0 else None)
plot_gmm_ellipses(ax, ref_mean[::6], ref_cov[::6], n_std=2, color="C0", alpha=0.15, show_means=False,
                  label="TP-GMR 2-sigma (every 6th step)")
ax.plot(ref_mean[:, 0], ref_mean[:, 1], color="C0", lw=2, label="TP-GMR mean (reference)")
ax.plot(x_ric[:, 0], x_ric[:, 1], color="C1", lw=1.5, label="LQT from a 4.2 cm offset")
ax.plot(x_push[:, 0], x_push[:, 1], color="C3", lw=1.5, ls="--", label="LQT feedback, pushed at 0.5 s")
ax.plot(*via, "k*", ms=10, label="via point")
ax.plot(*situation["goal_pos"][0], "kX", ms=8, label="goal")
ax.set_xlabel("x (m)"); ax.set_ylabel("y (m)"); ax.set_title("a new situation: reference and LQT")
ax.set_aspect("equal"); ax.legend(fontsize=7, loc="lower left")
ax = fig.add_subplot(2, 2, 2)
ax.plot(time_s, 100 * (x_ric[:, :2] - ref_mean).norm(dim=-1), color="C1", label="plan")
ax.plot(time_s, 100 * (x_push[:, :2] - ref_mean).norm(dim=-1), color="C3", ls="--", label="pushed")
ax.plot(time_s, 100 * 2 * torch.linalg.eigvalsh(ref_cov)[:, -1].sqrt(), color="C0", lw=1, label="2-sigma of the reference")
ax.set_ylabel("distance to the reference (cm)"); ax.set_title("tracking"); ax.legend(fontsize=7)
ax = fig.add_subplot(2, 2, 4)
ax.plot(time_s[:-1], u_push.norm(dim=-1), color="C3", label="|u| pushed (m/s^2)")
ax.plot(time_s[:-1], u_ric.norm(dim=-1), color="C1", label="|u| plan (m/s^2)")
ax.set_xlabel("time (s)"); ax.set_ylabel("acceleration (m/s^2)")
ax2 = ax.twinx()
ax2.semilogy(time_s[:-1], torch.linalg.matrix_norm(gains.K[..., :2], ord=2), color="k", lw=1, label="|K_t| position gain")
ax2.set_ylabel("position gain (1/s^2)")
ax.set_title("control and feedback gain")
lines = ax.get_legend_handles_labels(); lines2 = ax2.get_legend_handles_labels()
ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=7, loc="upper right")
fig.tight_layout()
print(f"notebook run time so far: {time.perf_counter() - t_start:.1f} s")"""),
    ("md", """The position gain is largest where the reference is precise (around the via point at 1 s
and towards the goal) and smaller where the demonstrations vary (around 0.5 s and 1.5 s, where
TP-GMR hands over between components and its covariance grows): there the plan cuts the
reference's corners and the push is absorbed gradually; the controller does not fight a
deviation more than the task requires, and is back on the reference where it matters. The gains
and feed-forward terms are those a robot's feedback loop uses (`gains.control(t, x)`); on the
simulated robots this is the next step (issue 25, item 3)."""),
]


def build() -> nbf.NotebookNode:
    return notebook(cells)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--execute", action="store_true")
    args = ap.parse_args()
    write_and_run(build(), OUT, execute=args.execute, raise_on_error=True)


if __name__ == "__main__":
    main()
