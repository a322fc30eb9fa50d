"""Record reference trajectories of the single-seed FFFBAgent (tests/test_batched.py replays them).

For each method (fffb and the four ablations) and agent seed, the agent is driven on the real
``cartpole-bullet`` env with episode resets (env reset seeds ``protocols.train.episode_seed``); per
step we keep obs, next_obs, reward, terminated, truncated, the env-space action and every metric
``observe`` returns. The test replays the recorded transitions (teacher forcing), so it needs no
env and compares actions and metrics step by step.

The files are named by ATen's CPU capability (``torch.backends.cpu.get_cpu_capability()``):
SIMD kernels round transcendental functions differently in their vector body and scalar tail, so
trajectories are reproducible bit for bit only under the same capability. ``default`` (scalar
kernels everywhere, ``ATEN_CPU_CAPABILITY=default``) makes every result independent of where an
element falls in a tensor, hence of how many seeds are batched: the batched equivalence tests use
that reference.

Run from the repository root, with the single-seed implementation of commit bb2ec43:

    git archive bb2ec43 fffb | tar -x -C /tmp/old
    PYTHONPATH=/tmp/old:. python tests/data/make_reference.py --commit bb2ec43
    ATEN_CPU_CAPABILITY=default PYTHONPATH=/tmp/old:. python tests/data/make_reference.py \
        --commit bb2ec43

Writes tests/data/reference_<capability>_<method>.npz.
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

import numpy as np
import torch

import tasks
from fffb import FFFBAgent, FFFBConfig
from protocols import methods

try:
    from protocols.run import episode_seed
except ImportError:  # the single-seed code this script runs with keeps it in protocols.train
    from protocols.train import episode_seed

HERE = Path(__file__).parent
SEEDS = (0, 1, 2)
STEPS = {"fffb": 300, "fffb-no-reg": 100, "fffb-sum": 100, "fffb-full-graph": 100,
         "fffb-mse-value": 100}  # fmt: skip
ABLATIONS = {"fffb": {}, "fffb-no-reg": {"beta_a": 0.0}, "fffb-sum": {"composition": "sum"},
             "fffb-full-graph": {"eta": 1.0}, "fffb-mse-value": {"value_loss": "mse"}}  # fmt: skip


def record(method: str, seed: int, steps: int) -> dict[str, np.ndarray]:
    env = tasks.make("cartpole-bullet")
    low, high = env.action_space.low, env.action_space.high
    agent = FFFBAgent(env.observation_space.shape[0], low, high, seed,
                      FFFBConfig(**ABLATIONS[method]))  # fmt: skip
    out: dict[str, list] = {k: [] for k in ("obs", "next_obs", "reward", "terminated",
                                            "truncated", "action", "reset")}  # fmt: skip
    metrics: dict[str, list] = {}
    episode, obs = 0, None
    for _ in range(steps):
        reset = obs is None
        if reset:
            agent.reset()
            obs, _ = env.reset(seed=episode_seed(seed, episode))
            episode += 1
        action = agent.act(obs)
        next_obs, reward, term, trunc, _ = env.step(action)
        m = agent.observe(obs, action, float(reward), next_obs, term, trunc)
        for k, v in (("obs", obs), ("next_obs", next_obs), ("reward", reward),
                     ("terminated", term), ("truncated", trunc), ("action", action),
                     ("reset", reset)):  # fmt: skip
            out[k].append(np.asarray(v))
        for k, v in m.items():
            metrics.setdefault(k, []).append(v)
        obs = None if (term or trunc) else next_obs
    env.close()
    data = {k: np.stack(v) for k, v in out.items()}
    data.update({f"metric_{k}": np.asarray(v, dtype=np.float64) for k, v in metrics.items()})
    return data


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--commit", help="the commit of the fffb package imported (default HEAD)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    assert set(ABLATIONS) <= set(methods.names())
    commit = (
        args.commit
        or subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, cwd=HERE, check=True
        ).stdout.strip()
    )
    capability = torch.backends.cpu.get_cpu_capability().lower()
    import fffb

    print("fffb from", fffb.__file__, "capability", capability)
    for method, steps in STEPS.items():
        arrays = {}
        for seed in SEEDS:
            for k, v in record(method, seed, steps).items():
                arrays[f"s{seed}_{k}"] = v
        arrays["commit"] = np.asarray(commit)
        arrays["capability"] = np.asarray(capability)
        arrays["seeds"] = np.asarray(SEEDS)
        np.savez_compressed(HERE / f"reference_{capability}_{method}.npz", **arrays)
        print(method, "steps", steps, "resets", [int(arrays[f"s{s}_reset"].sum()) for s in SEEDS])


if __name__ == "__main__":
    main()
