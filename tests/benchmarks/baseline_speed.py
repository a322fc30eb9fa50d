"""The baselines' learners alone (act + observe on synthetic cart-pole-sized observations, no
env): ms per seed-step of each one-seed reference (``ActorCriticReference``, ``LSTMReference``)
and of the seed-batched implementations (``BatchedActorCritic``, ``BatchedLSTM``; eager and fused
kernels) at N = 1, 10 and 30 seeds, in one process, interleaved, each row's throughput as a
ratio to its method's reference.

Run: PYTHONPATH=. python tests/benchmarks/baseline_speed.py [--pause PID,PID,...] [--rounds R]
[--methods actor-critic,lstm]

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
from baselines.config import ActorCriticConfig, LSTMConfig
from baselines.lstm import BatchedLSTM, LSTMReference

SIZES = [(1, "reference"), (1, "eager"), (1, "fused"), (10, "eager"), (10, "fused"),
         (30, "eager"), (30, "fused")]  # fmt: skip
LEARNERS = {"actor-critic": (ActorCriticReference, BatchedActorCritic, ActorCriticConfig),
            "lstm": (LSTMReference, BatchedLSTM, LSTMConfig)}  # fmt: skip
LOW, HIGH = np.array([-1.0], np.float32), np.array([1.0], np.float32)


def stepper(method: str, n: int, kind: str):
    reference, batched, config = LEARNERS[method]
    cfg = config()
    rng = np.random.default_rng(0)
    if kind == "reference":
        agent = reference(5, LOW, HIGH, 0, cfg)

        def step():
            obs = rng.normal(size=5).astype(np.float32)
            agent.observe(obs, agent.act(obs), 1.0, rng.normal(size=5).astype(np.float32),
                          False, False)  # fmt: skip

        return step
    core = batched(5, LOW, HIGH, list(range(n)), cfg, fused=kind == "fused")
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
    parser.add_argument("--methods", default="actor-critic,lstm", help="of: " + ", ".join(LEARNERS))
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cases = [(m, n, kind) for m in args.methods.split(",") for n, kind in SIZES]
    steps = {case: stepper(*case) for case in cases}
    for step in steps.values():  # warm-up (and the fused kernels' compile)
        for _ in range(30):
            step()
    pids = [int(p) for p in args.pause.split(",") if p.strip()]
    total = dict.fromkeys(cases, 0.0)
    with paused(pids):
        for _ in range(args.rounds):
            for case, step in steps.items():
                t0 = time.perf_counter()
                for _ in range(20):
                    step()
                total[case] += time.perf_counter() - t0
    header = (
        "| method | seeds N | implementation | ms per step | ms per seed-step | x the reference |"
    )
    print(header)
    print("| --- | --- | --- | --- | --- | --- |")
    for method, n, kind in cases:
        base = total[(method, 1, "reference")] / (20 * args.rounds)
        ms = total[(method, n, kind)] / (20 * args.rounds)
        reference, batched, _ = LEARNERS[method]
        name = reference.__name__ if kind == "reference" else f"{batched.__name__}, {kind}"
        print(
            f"| {method} | {n} | {name} | {ms * 1e3:.2f} | {ms * 1e3 / n:.2f} | "
            f"{base * n / ms:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
