"""Any device (issue 24, item 4): the same fits and reproductions on the CPU and, when present, CUDA.

    python bench/bench_devices.py          # GMM EM (N = 1e5), TP-GMM EM, batched TP-GMR + rollout
    python bench/bench_devices.py --tiny   # smoke run (seconds)

Each workload runs on every available device (the CPU always, ``cuda`` when
``torch.cuda.is_available()``; otherwise it prints "CUDA not available on this machine" and
times the CPU only), float64, median of ``--repeats`` (CUDA timings synchronise before reading
the clock). Workloads: a GMM fit (K = 10, D = 3, 20 EM iterations), a TP-GMM fit (reaching task,
P = 2, K = 4, 20 iterations), and a batch of 16 skills' TP-GMR of 200 steps plus the
spring-damper loop (3.15). The CPU and CUDA fits are compared (largest relative difference of
the means).
"""
from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import limit_blas_threads, load_average  # noqa: E402

limit_blas_threads()

import torch  # noqa: E402

import torch_tpgmm as tg  # noqa: E402
from torch_tpgmm.datasets.synthetic import reaching_task  # noqa: E402
from torch_tpgmm.dynamics import SpringDamperSystem  # noqa: E402

warnings.simplefilter("ignore")  # fixed iteration counts: ConvergenceWarning on purpose
F64 = torch.float64


def _time(fn, dev, repeats):
    def sync():
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
    fn()  # warm-up
    ts = []
    for _ in range(repeats):
        sync()
        t0 = time.perf_counter()
        out = fn()
        sync()
        ts.append(time.perf_counter() - t0)
    return sorted(ts)[len(ts) // 2], out


def workloads(tiny: bool):
    N, iters, B, T = (2000, 3, 3, 20) if tiny else (100_000, 20, 16, 200)
    g = torch.Generator().manual_seed(0)
    X = torch.randn(N, 3, generator=g, dtype=F64) + 3 * (torch.arange(N) % 10)[:, None].to(F64)
    d = reaching_task(n_demos=4, n_steps=T // 2 if tiny else 200, moving=True)
    skills = [reaching_task(n_demos=2, n_steps=T, moving=False, random_state=s) for s in range(B)]
    Xs = torch.stack([s.X for s in skills])
    idx = torch.arange(2) * T
    frs = tg.Frames(torch.stack([s.frames.A[idx] for s in skills]), torch.stack([s.frames.b[idx] for s in skills]))

    def gmm(dev):
        Xd = X.to(dev)
        return lambda: tg.GMM(10, 3, max_iter=iters, tol=0.0, dtype=F64, device=dev).fit(Xd).means

    def tpgmm(dev):
        Xd = d.X.to(dev)
        fr = tg.Frames(d.frames.A.to(dev), d.frames.b.to(dev))
        return lambda: tg.TPGMM(4, 2, 3, max_iter=iters, tol=0.0, dtype=F64, device=dev).fit(
            Xd, fr, lengths=d.lengths).means

    def rollout(dev):
        fr = tg.Frames(frs.A.to(dev), frs.b.to(dev))
        m = tg.TPGMM(4, 2, 3, batch_shape=(B,), max_iter=iters, dtype=F64, device=dev).fit(
            Xs.to(dev), fr, lengths=[T, T])
        system = SpringDamperSystem(m, kP=100.0, precision_range=(1.0, 1e3))
        return lambda: system.rollout(T, 0.01, fr[:, 0]).x

    return {f"GMM fit (N = {N}, K = 10, D = 3, {iters} iterations)": gmm,
            f"TP-GMM fit (reaching, P = 2, K = 4, {iters} iterations)": tpgmm,
            f"TP-GMR + rollout of {B} skills ({T} steps)": rollout}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    devices = [torch.device("cpu")]
    if torch.cuda.is_available():
        devices.append(torch.device("cuda"))
    else:
        print("CUDA not available on this machine: timing the CPU only")
    print(load_average())
    repeats = 1 if a.tiny else a.repeats
    for name, make in workloads(a.tiny).items():
        results = {}
        for dev in devices:
            t, out = _time(make(dev), dev, repeats)
            results[dev.type] = out.detach().cpu()
            print(f"{name:55s} {dev.type:5s} {t * 1e3:10.1f} ms")
        if "cuda" in results:
            ref = results["cpu"]
            print(f"{'':55s} CUDA vs CPU: largest relative difference "
                  f"{float((results['cuda'] - ref).abs().max() / ref.abs().max()):.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
