"""Command line: ``python -m torch_tpgmm demo --out results/``.

Sub-commands:
  demo   the main job (default ``--task sweeping``): the thesis's dust-sweeping task with missing
         frames (4.2) on the simulated Barrett WAM, headless - records kinesthetic demonstrations,
         fits a TP-GMM, reproduces it in PyBullet in new situations with and without a dust frame,
         writes figures, rendered snapshots, metrics.json, reproductions.npz and the model's
         state_dict. ``--task reaching``: the 2-D reaching demo with moving frames and occlusions.
"""
from __future__ import annotations
from .experiments.reaching_demo import run
from .experiments.sweeping import main as sweeping_main

import argparse
import json
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m torch_tpgmm", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="the main job: dust sweeping on the simulated WAM (headless)")
    demo.add_argument("--task", choices=["sweeping", "reaching"], default="sweeping",
                      help="sweeping: WAM dust sweeping with missing frames (4.2); reaching: 2-D reaching demo")
    demo.add_argument("--out", default="results", help="output folder for figures and metrics.json")
    demo.add_argument("--demos", type=int, default=8, help="reaching: number of demonstrations")
    demo.add_argument("--components", type=int, default=8, help="reaching: number of Gaussian components")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quick", action="store_true", help="smaller problem (for tests)")
    args = parser.parse_args(argv)

    if args.command == "demo":
        if args.task == "reaching":

            metrics = run(args.out, n_demos=args.demos, n_components=args.components, random_state=args.seed, quick=args.quick)
            print(json.dumps(metrics, indent=2))
            print(f"figures and metrics.json written to {args.out}/")
        else:

            return sweeping_main(["--out", args.out, "--seed", str(args.seed)] + (["--quick"] if args.quick else []))
    return 0


if __name__ == "__main__":
    sys.exit(main())
