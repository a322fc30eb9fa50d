"""Two versions of the compiled step side by side in one process: this checkout's
``fffb/compiled.py`` and another file of it (e.g. a worktree of an older commit), each driving its
own learner, ten act + observe steps of one then ten of the other, in turn; ms per seed-step of
each and their ratio. Interleaving in one process makes the ratio robust to the load beside it
(both versions see the same), which separate runs on a shared machine are not.

Run: PYTHONPATH=. python tests/benchmarks/compiled_ab.py OTHER/fffb/compiled.py [--seeds 30]
[--seconds 80] [--pause PID,PID,...]

Only ``fffb/compiled.py`` is swapped, with the ``fffb/tail.py`` (and its ``tail.c``) beside it
where there is one: the rest of ``fffb`` is this checkout's, so the other files must fit it (a
change confined to those modules). Both programs are compiled first (minutes each on
a fresh machine, then inductor's cache); ``--pause`` stops the given processes (SIGSTOP) while
timing and resumes them after.
"""

import argparse
import importlib.util
import os
import sys
import time

import torch
from learner_speed import paused, stepper

import fffb.compiled
from fffb.method import DIAGNOSE_EVERY


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("other", help="the other version's fffb/compiled.py")
    parser.add_argument("--seeds", type=int, default=30)
    parser.add_argument("--seconds", type=float, default=80.0)
    parser.add_argument("--pause", default="", help="PIDs to stop while timing, comma-separated")
    args = parser.parse_args(argv)
    if not os.path.isfile(args.other):
        parser.error(f"{args.other}: no such file (give the other version's fffb/compiled.py)")
    torch.set_num_threads(1)
    spec = importlib.util.spec_from_file_location("fffb_compiled_other", args.other)
    other = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(other)
    beside = os.path.join(os.path.dirname(args.other), "tail.py")
    if os.path.isfile(beside):  # that version's C tail (fffb/tail.py and its tail.c) with it
        spec = importlib.util.spec_from_file_location("fffb_tail_other", beside)
        other.tail = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(other.tail)
    modules = {"other": other, "this": fffb.compiled}
    n = args.seeds
    steppers = {k: stepper(n, "compiled") for k in modules}

    def step(k):
        # BatchedFFFB._observe imports CompiledStep from fffb.compiled at each call
        sys.modules["fffb.compiled"] = modules[k]
        steppers[k]()

    for k in modules:  # compile (or load) and warm up
        for _ in range(25):
            step(k)
    total, count = dict.fromkeys(modules, 0.0), dict.fromkeys(modules, 0)
    try:
        with paused([int(p) for p in args.pause.split(",") if p]):
            start = time.time()
            while time.time() - start < args.seconds:
                for k in modules:
                    t = time.perf_counter()
                    for _ in range(10):
                        step(k)
                    total[k] += time.perf_counter() - t
                    count[k] += 10
    finally:
        sys.modules["fffb.compiled"] = fffb.compiled
    per = {k: total[k] / count[k] / n * 1e3 for k in modules}
    every = f"every {DIAGNOSE_EVERY}th the eager diagnostics step"
    print(f"N = {n}, {count['this']} steps each ({every})")
    print(f"  {args.other}: {per['other']:.2f} ms per seed-step")
    print(f"  fffb/compiled.py: {per['this']:.2f} ms per seed-step")
    print(f"  other / this: {per['other'] / per['this']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
