"""Peak memory of TP-GMR over long reproductions (issue 11, bounded memory).

    python bench/bench_memory.py                 # 1e5 steps, P = 8, D = 7, K = 20 (the issue's setting)
    python bench/bench_memory.py --steps 3000    # shorter
    python bench/bench_memory.py --tiny          # smoke run
    python bench/bench_memory.py --steps 20000 --no-importance --autograd --json   # what tests/test_memory_bound.py runs

Runs TP-GMR (and frame importance) in a fresh subprocess per setting, frames moving at
every step, without autograd (``torch.set_grad_enabled(False)``; ``--autograd`` keeps it on), and prints the whole process's peak RSS (``resource.getrusage`` maxrss), the
frames' own size and the wall time. ``--check`` compares the means with TP-GMR run on
1024-step chunks by hand (bit-identical: chunks of a multiple of 64 steps, see
``torch_tpgmm.core.linalg.CHUNK_ALIGN``) and on 1000-step chunks (equal to rounding).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r'''
import json, resource, sys, time
import torch
import torch_tpgmm as tg
torch.set_num_threads(1)
T, P, D, K, check, importance = (int(a) for a in sys.argv[1:7])
autograd = len(sys.argv) > 7 and sys.argv[7] == "1"
torch.set_grad_enabled(autograd)  # the parameters require grad: with autograd a graph is recorded
g = torch.Generator().manual_seed(0)
tp = tg.TPGMM(K, P, D, dtype=torch.float64)
with torch.no_grad():
    tp.means.copy_(torch.randn(P, K, D, generator=g, dtype=torch.float64))
    tp.raw_scale_tril.copy_(0.1 * torch.randn(P, K, D, D, generator=g, dtype=torch.float64))
    tp.logits.copy_(torch.randn(K, generator=g, dtype=torch.float64))
tp._mark_fitted()  # parameters written by hand
# frames moving at every step: a slow rotation in the (1, 2) plane and a drifting origin per frame
t = torch.linspace(0, 1, T, dtype=torch.float64)
A = torch.eye(D, dtype=torch.float64).repeat(T, P, 1, 1)
ang = t[:, None] * torch.arange(1, P + 1, dtype=torch.float64)
A[:, :, 1, 1] = ang.cos(); A[:, :, 1, 2] = -ang.sin(); A[:, :, 2, 1] = ang.sin(); A[:, :, 2, 2] = ang.cos()
del ang
b = t[:, None, None] * torch.arange(1, P * D + 1, dtype=torch.float64).view(1, P, D) / (P * D)
frames = tg.Frames(A, b)
x_in = t[:, None].clone()
frame_bytes = A.numel() * 8 + b.numel() * 8 + frames.mask.numel()
rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
t0 = time.perf_counter()
mean, cov = tp.regress(x_in, frames, [0], list(range(1, D)))
elapsed = time.perf_counter() - t0
out = dict(T=T, frames_MB=frame_bytes / 2**20, rss_before_MB=rss0 / 2**20, regress_s=elapsed,
           peak_after_regress_MB=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
if importance:
    t0 = time.perf_counter()
    imp = tp.frame_importance(x_in, frames, [0], list(range(1, D)))
    out["importance_s"] = time.perf_counter() - t0
out["peak_rss_MB"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
if check:
    step = 1024
    parts = [tp.regress(x_in[s:s + step], frames[s:s + step], [0], list(range(1, D)))[0] for s in range(0, T, step)]
    out["equal_to_1024_chunks"] = bool(torch.equal(torch.cat(parts), mean))
    parts = [tp.regress(x_in[s:s + 1000], frames[s:s + 1000], [0], list(range(1, D)))[0] for s in range(0, T, 1000)]
    out["max_abs_diff_to_1000_chunks"] = float((torch.cat(parts) - mean).abs().max())
print(json.dumps(out))
'''


def run(T, P, D, K, check=False, importance=True, autograd=False) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-c", CHILD, str(T), str(P), str(D), str(K), str(int(check)), str(int(importance)), str(int(autograd))],
                          env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(proc.stderr[-3000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke run: 2000 steps, small model")
    ap.add_argument("--steps", type=int, default=100_000)
    ap.add_argument("--check", action="store_true", help="also compare with 1e3-step chunks")
    ap.add_argument("--no-importance", action="store_true", help="TP-GMR only (no frame importance)")
    ap.add_argument("--autograd", action="store_true",
                    help="grad mode on, the default user call (the model's parameters require grad: the "
                         "chunks are recorded as one autograd node that recomputes them in backward, so the "
                         "peak stays bounded as without autograd)")
    ap.add_argument("--json", action="store_true", help="also print the measurements as one JSON line (last)")
    args = ap.parse_args(argv)
    if args.tiny:
        r = run(2000, 2, 3, 4, check=True)
    else:
        r = run(args.steps, 8, 7, 20, check=args.check, importance=not args.no_importance, autograd=args.autograd)
    print(f"TP-GMR of {r['T']} steps: peak RSS {r['peak_rss_MB']:.0f} MB (frames {r['frames_MB']:.0f} MB, "
          f"before regress {r['rss_before_MB']:.0f} MB, after regress {r['peak_after_regress_MB']:.0f} MB), "
          f"regress {r['regress_s']:.2f} s"
          + (f", frame importance {r['importance_s']:.2f} s" if "importance_s" in r else "")
          + (f", bit-identical to 1024-step chunks: {r['equal_to_1024_chunks']}, max |diff| to 1000-step chunks "
             f"{r['max_abs_diff_to_1000_chunks']:.1e}" if "equal_to_1024_chunks" in r else ""))
    if args.json:
        print(json.dumps(r))
    return r


if __name__ == "__main__":
    main()
