"""The learner alone (act + observe of fffb on synthetic cart-pole-sized observations, no env):
ms per seed-step of each kernel choice at N = 1, 8, 15, 30 seeds, in one process, interleaved,
and each row's throughput as a ratio to the eager single-seed step.

Run: PYTHONPATH=. python tests/benchmarks/learner_speed.py [--pause PID,PID,...] [--device cuda]

Every path is warmed up first (``compiled`` compiles: minutes on a fresh machine, and again for
each new seed count), then each is timed twice, interleaved; a row is the better of its two
means (the mean counts the steps that measure the diagnostics, every
``fffb.method.DIAGNOSE_EVERY``-th, where the eager code measures the loss terms' gradients
besides the update). ``--pause`` stops the process
groups of the given processes (SIGSTOP) while timing and resumes them (SIGCONT) after, e.g. a
training run beside (its pid: its worker processes are in its group).
``--device cuda`` times the learner on that device instead (eager and fused at N = 1, 8, 30;
``fffb.device``), beside the CPU's eager single-seed step that every ratio is taken to; each
step ends with its actions copied to the CPU, so a GPU step is timed to its end.
"""

import argparse
import contextlib
import os
import signal
import sys
import time

import numpy as np
import torch

from fffb.method import BatchedFFFB

CASES = [(1, "eager"), (1, "fused"), (1, "compiled"), (8, "fused"), (8, "compiled"),
         (15, "fused"), (15, "compiled"), (30, "fused"), (30, "compiled")]  # fmt: skip
DEVICE_CASES = [(1, "eager"), (1, "fused"), (8, "eager"), (8, "fused"), (30, "eager"),
                (30, "fused")]  # fmt: skip
ROUNDS = {1: 200, 8: 60, 15: 40, 30: 40}


def stepper(n: int, kernels: str, device: str = "cpu"):
    core = BatchedFFFB(5, np.array([-1.0]), np.array([1.0]), list(range(n)),
                       fused=kernels != "eager", compiled=kernels == "compiled",
                       device=device)  # fmt: skip
    rng = np.random.default_rng(0)
    state = {"obs": rng.normal(size=(n, 5)).astype(np.float32)}

    def step():
        obs = state["obs"]
        action = core.act(obs)
        nxt = rng.normal(size=(n, 5)).astype(np.float32)
        core.observe(obs, action, np.ones(n), nxt, np.zeros(n, bool), np.zeros(n, bool))
        state["obs"] = nxt

    return step


@contextlib.contextmanager
def paused(pids):
    """Stop the process group of each of ``pids`` (SIGSTOP) for the block and resume it
    (SIGCONT) after, also when the block fails or this process gets SIGTERM: a ``fffb run``
    trains in worker processes of its group, which stopping its own pid alone would leave
    running. A pid with no process, or in this process's own group, is reported and skipped."""
    stopped = []

    def resume(*_):
        for group in stopped:
            os.killpg(group, signal.SIGCONT)
        sys.exit(1)

    signal.signal(signal.SIGTERM, resume)
    try:
        for pid in pids:
            try:
                group = os.getpgid(pid)
            except ProcessLookupError:
                print(f"--pause: no process {pid}, not paused", file=sys.stderr)
                continue
            if group == os.getpgrp():
                print(f"--pause: {pid} is in this process's group, not paused", file=sys.stderr)
            elif group not in stopped:
                os.killpg(group, signal.SIGSTOP)
                stopped.append(group)
        yield
    finally:
        for group in stopped:
            os.killpg(group, signal.SIGCONT)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pause", default="", help="PIDs to stop while timing, comma-separated")
    parser.add_argument("--device", default="cpu", help="time the learner there (e.g. cuda)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    pids = [int(p) for p in args.pause.split(",") if p]
    if args.device == "cpu":
        cases = [(n, k, "cpu") for n, k in CASES]
    else:
        cases = [(1, "eager", "cpu")] + [(n, k, args.device) for n, k in DEVICE_CASES]
    steppers = {}
    start = time.time()
    for case in cases:
        steppers[case] = step = stepper(*case)
        for _ in range(25):  # a diagnostics step, and the compile
            step()
    print(f"warm-up {time.time() - start:.0f} s", flush=True)

    means: dict = {}
    with paused(pids):
        for _ in range(2):
            for case, step in steppers.items():
                times = []
                for _ in range(ROUNDS[case[0]]):
                    t = time.perf_counter()
                    step()
                    times.append(time.perf_counter() - t)
                means.setdefault(case, []).append(float(np.mean(times)))
    base = min(means[(1, "eager", "cpu")])
    print("| seeds N | kernels | device | ms per step | ms per seed-step | x eager single seed |")
    print("| --- | --- | --- | --- | --- | --- |")
    for (n, kernels, device), values in means.items():
        mean = min(values)
        print(f"| {n} | {kernels} | {device} | {mean * 1e3:.1f} | {mean * 1e3 / n:.2f} | "
              f"{base / (mean / n):.2f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
