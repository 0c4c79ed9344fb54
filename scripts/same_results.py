"""Do two source trees give the same fits and regressions on the fixtures? (issue 21)

    python scripts/same_results.py --out A.pt          # in tree A (imports its torch_tpgmm and tests/helpers.py)
    python scripts/same_results.py --out B.pt          # in tree B
    python scripts/same_results.py --compare A.pt B.pt # the largest relative difference per result

The cases run through ``tests/helpers.py``'s ``fit_*`` wrappers, which put each hyperparameter
where the tree's API takes it (constructor or ``fit``), so one script serves a tree before and
after an API change. Every fit runs a fixed number of EM iterations (``fixed_iterations``) from
the default initialisation, in float64, on the data sets under ``tests/data``: PbDlib's Data02
(GMM, TP-GMM with both E-steps and TP-GMR in new situations, the HMM), the thesis's missing-frames
release (TP-GMM with missing frames), a wrapped GMM on a periodic signal. Run it from the tree's
root with that tree's package importable (``PYTHONPATH=.``).
"""
from __future__ import annotations

import argparse
import math
import sys
import warnings
from pathlib import Path

import torch


def _cases() -> dict:
    root = Path.cwd()
    sys.path.insert(0, str(root / "tests"))
    sys.path.insert(0, str(root))
    import helpers as H
    import torch_tpgmm as tg

    warnings.simplefilter("ignore")
    torch.set_num_threads(1)
    data = H.find_fixtures_dir()
    out = {"torch_tpgmm": tg.__file__}
    X, A, b, lengths, _ = H.load_data02(data)
    frames = tg.Frames(A, b).repeat_interleave(lengths)
    it = H.fixed_iterations(30)

    gmm = H.fit_gmm(X, 5, lengths=lengths, **it)
    out["gmm"] = [gmm.weights, gmm.means, gmm.covariances]
    mean, cov = H.regress(gmm, X[:200, :1], [0], [1, 2])
    out["gmm_regress"] = [mean, cov]
    for e_step in ("thesis", "tensor"):
        tp = H.fit_tpgmm(X, frames, 3, lengths=lengths, e_step=e_step, **it)
        out[f"tpgmm_{e_step}"] = [tp.weights, tp.means, tp.covariances]
        new = tg.Frames(A[0] * 1.1, b[0] + 0.2)
        with torch.no_grad():
            m, c = H.regress(tp, X[:200, :1], new, [0], [1, 2])
        out[f"tpgmr_{e_step}"] = [m, c]
    hmm = H.fit_hmm(X[:, 1:], 6, lengths=lengths, **it)
    out["hmm"] = [p.detach().clone() for p in hmm.state_dict().values() if torch.is_tensor(p) and p.is_floating_point()]
    Xm, fm, lm, _ = H.load_missing_frames(data)
    fm = fm.repeat_interleave(lm)
    mask = torch.ones(fm.mask.shape, dtype=torch.bool)
    mask[: lm[0], 1] = False                          # the first demonstration misses frame 1
    tpm = H.fit_tpgmm(Xm, fm.with_mask(mask), 4, lengths=lm, **it)
    out["tpgmm_missing"] = [tpm.weights, tpm.means, tpm.covariances]
    th = torch.linspace(0, 6 * math.pi, 600, dtype=torch.float64)
    Xw = torch.stack([th % (2 * math.pi), torch.sin(th) + 0.05 * torch.cos(7 * th)], -1)
    wr = H.fit_wrapped(Xw, 4, [2 * math.pi, 0.0], **it)
    out["wrapped"] = [wr.weights, wr.means, wr.covariances]
    return {k: ([t.detach().clone() for t in v] if isinstance(v, list) else v) for k, v in out.items()}


def compare(a: dict, b: dict) -> float:
    worst = 0.0
    for k in a:
        if k == "torch_tpgmm":
            print(f"trees: {a[k]}  vs  {b[k]}")
            continue
        if k not in b:
            print(f"{k:18s} missing in the second file")
            continue
        if len(a[k]) != len(b[k]) or any(x.shape != y.shape for x, y in zip(a[k], b[k])):
            print(f"{k:18s} different shapes")
            worst = math.inf
            continue
        # equal entries (an HMM's log 0 = -inf too) differ by 0
        d = max(float(torch.where(x == y, 0.0, (x - y).abs()).max()
                      / y[torch.isfinite(y)].abs().max().clamp_min(1e-300)) for x, y in zip(a[k], b[k]))
        worst = max(worst, d)
        print(f"{k:18s} largest relative difference {d:.2e}")
    print(f"worst {worst:.2e}")
    return worst


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", help="write this tree's results to this .pt file")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two result files")
    a = ap.parse_args(argv)
    if a.compare:
        compare(torch.load(a.compare[0]), torch.load(a.compare[1]))
        return 0
    if not a.out:
        ap.error("give --out or --compare")
    torch.save(_cases(), a.out)
    print(f"written {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
