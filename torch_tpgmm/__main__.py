"""Command line: ``python -m torch_tpgmm demo --out results/``.

Sub-commands:
  demo   learn a task-parameterized skill from built-in demonstrations, reproduce it in
         new situations (moving frames, occlusions), write figures and metrics.json.
"""
from __future__ import annotations

import argparse
import json
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m torch_tpgmm", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="learn and reproduce a task-parameterized skill (headless)")
    demo.add_argument("--out", default="results", help="output folder for figures and metrics.json")
    demo.add_argument("--demos", type=int, default=8, help="number of demonstrations")
    demo.add_argument("--components", type=int, default=8, help="number of Gaussian components")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--quick", action="store_true", help="smaller problem (for tests)")
    args = parser.parse_args(argv)

    if args.command == "demo":
        from .experiments.reaching_demo import run

        metrics = run(args.out, n_demos=args.demos, n_components=args.components, seed=args.seed, quick=args.quick)
        print(json.dumps(metrics, indent=2))
        print(f"figures and metrics.json written to {args.out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
