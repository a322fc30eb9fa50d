"""How far the compiled update (``BatchedFFFB(compiled=True)``) drifts from the eager one (fused
kernels) over a few hundred steps: the same seeds and synthetic observations on both, the
largest difference of any action over the steps and of any parameter after them, for each group
size N. ``tests/test_compiled.py --compiled`` bounds these at N = 2; this prints them.

Run: PYTHONPATH=. python tests/benchmarks/compiled_equivalence.py [--seeds 1,2,8] [--steps 300]

The two paths round differently (the compiler contracts and orders its sums its own way), and
the online update amplifies a difference of rounding over the steps, so the drift grows with
the steps and differs from seed to seed: a larger group has more seeds, whose largest drift is
the one printed.
"""

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from test_compiled import HIGH, LOW, _steps

from fffb.method import BatchedFFFB


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", default="1,2,8", help="group sizes, comma-separated")
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print("| seeds N | steps | largest action difference | largest parameter difference "
          "| largest parameter |")  # fmt: skip
    print("| --- | --- | --- | --- | --- |")
    for n in (int(x) for x in args.seeds.split(",")):
        compiled = BatchedFFFB(5, LOW, HIGH, list(range(n)), compiled=True)
        eager = BatchedFFFB(5, LOW, HIGH, list(range(n)), fused=True)
        worst = 0.0
        for (a1, _), (a2, _) in zip(_steps(compiled, args.steps), _steps(eager, args.steps),
                                    strict=True):  # fmt: skip
            worst = max(worst, float(np.abs(a1 - a2).max()))
        param = float((compiled.flat - eager.flat).abs().max())
        print(f"| {n} | {args.steps} | {worst:.3g} | {param:.3g} | "
              f"{float(eager.flat.abs().max()):.3g} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
