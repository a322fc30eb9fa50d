"""Per-step latency of an exported policy (``fffb.export``, TorchScript, one thread): the goal
is < 1 ms a step on one core. The policy is untrained (latency does not depend on training).

Run: PYTHONPATH=. python -m pytest tests/benchmarks/test_export_latency.py --benchmark-only
"""

import pytest
import torch

import tasks
from fffb import FFFBAgent
from fffb.export import ExportedPolicy


@pytest.mark.parametrize("mode", ["fb", "ff", "composed"])
def test_exported_policy_step(benchmark, mode):
    torch.set_num_threads(1)
    env = tasks.make("cartpole-bullet")
    agent = FFFBAgent(5, env.action_space.low, env.action_space.high, 0)
    module = torch.jit.script(ExportedPolicy(agent, mode))
    obs = None if mode == "ff" else torch.as_tensor(env.reset(seed=0)[0])
    for _ in range(50):  # TorchScript's profiling executor optimises after a few calls
        module(obs)
    benchmark(module, obs)
