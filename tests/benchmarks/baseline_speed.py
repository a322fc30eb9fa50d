"""The actor-critic baseline's learner alone (act + observe on synthetic cart-pole-sized
observations, no env): ms per seed-step of the one-seed reference (``ActorCriticReference``) and
of the seed-batched implementation (``BatchedActorCritic``, eager and fused kernels) at N = 1,
10 and 30 seeds, in one process, interleaved, each row's throughput as a ratio to the
reference's.

Run: PYTHONPATH=. python tests/benchmarks/baseline_speed.py [--pause PID,PID,...] [--rounds R]

Every case is warmed up first (the fused kernels compile for their parameter layout: seconds to
minutes on a fresh machine), then timed in R rounds of 20 steps each, the cases interleaved
within a round; a row is the mean over its rounds. ``--pause`` stops the given processes
(SIGSTOP) while timing and resumes them after (``learner_speed.paused``).
"""

import argparse
import time

import numpy as np
import torch
from learner_speed import paused

from baselines.actor_critic import ActorCriticReference, BatchedActorCritic
from baselines.config import ActorCriticConfig

CASES = [(1, "reference"), (1, "eager"), (1, "fused"), (10, "eager"), (10, "fused"),
         (30, "eager"), (30, "fused")]  # fmt: skip
LOW, HIGH = np.array([-1.0], np.float32), np.array([1.0], np.float32)


def stepper(n: int, kind: str):
    cfg = ActorCriticConfig()
    rng = np.random.default_rng(0)
    if kind == "reference":
        agent = ActorCriticReference(5, LOW, HIGH, 0, cfg)

        def step():
            obs = rng.normal(size=5).astype(np.float32)
            agent.observe(obs, agent.act(obs), 1.0, rng.normal(size=5).astype(np.float32),
                          False, False)  # fmt: skip

        return step
    core = BatchedActorCritic(5, LOW, HIGH, list(range(n)), cfg, fused=kind == "fused")
    no = np.zeros(n, bool)

    def step():
        obs = rng.normal(size=(n, 5)).astype(np.float32)
        core.observe(obs, core.act(obs), np.ones(n), rng.normal(size=(n, 5)).astype(np.float32),
                     no, no)  # fmt: skip

    return step


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pause", default="", help="PIDs to stop while timing (comma-separated)")
    parser.add_argument("--rounds", type=int, default=10, help="timed rounds of 20 steps per case")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    steps = {case: stepper(*case) for case in CASES}
    for step in steps.values():  # warm-up (and the fused kernels' compile)
        for _ in range(30):
            step()
    pids = [int(p) for p in args.pause.split(",") if p.strip()]
    total = dict.fromkeys(CASES, 0.0)
    with paused(pids):
        for _ in range(args.rounds):
            for case, step in steps.items():
                t0 = time.perf_counter()
                for _ in range(20):
                    step()
                total[case] += time.perf_counter() - t0
    base = total[(1, "reference")] / (20 * args.rounds)
    print("| seeds N | implementation | ms per step | ms per seed-step | seed-steps per s, "
          "x the reference |")  # fmt: skip
    print("| --- | --- | --- | --- | --- |")
    for n, kind in CASES:
        ms = total[(n, kind)] / (20 * args.rounds)
        name = "ActorCriticReference" if kind == "reference" else f"BatchedActorCritic, {kind}"
        print(f"| {n} | {name} | {ms * 1e3:.2f} | {ms * 1e3 / n:.2f} | {base * n / ms:.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
