"""Seed-batched stepping on cartpole-bullet with fffb: ms per seed-step for N = 1, 8, 15, 30 seeds
in one batch (env stepping, acting and the online update of every seed, episode resets included)
with each kernel choice (eager, fused, compiled), and the unbatched single-seed loop (FFFBAgent +
one env, eager: the agent the registry's ``methods.make`` builds; ``fffb train`` runs a seed as a
group of one, the ``N=1 fused`` row), all in the same benchmark run. Where CUDA is present, the
learner on the GPU too (``cuda`` rows, ``fffb.device``; the envs stay in this process).

Run: PYTHONPATH=. python -m pytest tests/benchmarks/test_batched_speed.py --benchmark-only -s
The last test prints the table (ms per seed-step, and each row's throughput ratio to the
unbatched loop). Timings on a shared machine are noisy: compare the ratios, within one run.
"""

import numpy as np
import pytest
import torch

import tasks
from protocols import methods

RESULTS: dict[str, tuple[int, float]] = {}  # name -> (seeds, mean seconds per step)
ROUNDS = {1: 100, 8: 40, 15: 20, 30: 20}


def _batched_stepper(n: int, kernels: str = "eager", device: str = "cpu"):
    envs = [tasks.make("cartpole-bullet") for _ in range(n)]
    core = methods.make_batched("fffb", envs[0].observation_space, envs[0].action_space,
                                list(range(n)), fused=kernels != "eager",
                                compiled=kernels == "compiled", device=device)  # fmt: skip
    obs = [env.reset(seed=i)[0] for i, env in enumerate(envs)]

    def step():
        stacked = np.stack(obs)
        actions = core.act(stacked)
        out = [env.step(actions[i]) for i, env in enumerate(envs)]
        nxt = np.stack([o[0] for o in out])
        metrics = core.observe(
            stacked,
            actions,
            np.array([o[1] for o in out]),
            nxt,
            np.array([o[2] for o in out]),
            np.array([o[3] for o in out]),
        )
        for i, o in enumerate(out):
            if o[2] or o[3]:
                core.reset(i)
                obs[i] = envs[i].reset()[0]
            else:
                obs[i] = o[0]
        return metrics

    return step


def _single_stepper():
    env = tasks.make("cartpole-bullet")
    agent = methods.make("fffb", env.observation_space, env.action_space, seed=0)
    state = {"obs": env.reset(seed=0)[0]}

    def step():
        obs = state["obs"]
        action = agent.act(obs)
        nxt, reward, term, trunc, _ = env.step(action)
        metrics = agent.observe(obs, action, float(reward), nxt, term, trunc)
        if term or trunc:
            agent.reset()
            nxt = env.reset()[0]
        state["obs"] = nxt
        return metrics

    return step


def test_unbatched_single_seed(benchmark):
    torch.set_num_threads(1)
    step = _single_stepper()
    for _ in range(10):
        step()
    metrics = benchmark.pedantic(step, rounds=100, iterations=1, warmup_rounds=5)
    assert np.isfinite(metrics["loss_all"])
    RESULTS["unbatched"] = (1, benchmark.stats.stats.mean)
    benchmark.extra_info["steps_per_s_per_seed"] = 1.0 / benchmark.stats.stats.mean


CASES = [(1, "eager"), (8, "eager"), (30, "eager"), (1, "fused"), (8, "fused"), (15, "fused"),
         (30, "fused"), (1, "compiled"), (8, "compiled"), (15, "compiled"),
         (30, "compiled")]  # fmt: skip
_no_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")
#: the learner on the GPU (device "cuda"; the step ends with its actions and metrics copied to
#: the CPU, so it is timed to its end)
CUDA_CASES = [(1, "eager"), (1, "fused"), (8, "fused"), (30, "eager"), (30, "fused")]
DEVICE_CASES = [(n, k, "cpu") for n, k in CASES] + [
    pytest.param(n, k, "cuda", marks=_no_cuda) for n, k in CUDA_CASES
]


@pytest.mark.parametrize(("n", "kernels", "device"), DEVICE_CASES)
def test_batched(benchmark, n, kernels, device):
    """kernels: ``eager``, ``fused`` (fffb.fused's two compiled kernels: what protocols.batched
    uses by default, for one seed too) or ``compiled`` (fffb.compiled, the update as one
    program; its first call compiles, minutes on a fresh machine, and a new seed count may compile
    again). Rounds are whole multiples of
    the diagnostics period (fffb.method.DIAGNOSE_EVERY: those steps take the eager code)."""
    torch.set_num_threads(1)
    step = _batched_stepper(n, kernels, device)
    for _ in range(3):  # the first fused or compiled call compiles
        step()
    metrics = benchmark.pedantic(step, rounds=ROUNDS[n], iterations=1, warmup_rounds=2)
    assert np.isfinite(metrics["loss_all"]).all()
    RESULTS[f"N={n} {kernels}" + ("" if device == "cpu" else f" {device}")] = (
        n, benchmark.stats.stats.mean
    )  # fmt: skip
    benchmark.extra_info["steps_per_s_per_seed"] = 1.0 / benchmark.stats.stats.mean
    benchmark.extra_info["seed_steps_per_s"] = n / benchmark.stats.stats.mean


def test_report_ratio(benchmark):
    """Print steps/s per seed and the throughput ratio (seed-steps/s) to the unbatched loop."""
    benchmark.pedantic(lambda: None, rounds=1, iterations=1)
    if "unbatched" not in RESULTS:
        pytest.skip("run the whole file")
    base = 1.0 / RESULTS["unbatched"][1]
    print("\nname                 ms/step   ms/seed-step   seed-steps/s   x unbatched")
    for name, (n, mean) in RESULTS.items():
        print(f"{name:19s} {mean * 1e3:8.1f}   {mean * 1e3 / n:12.2f}   {n / mean:12.1f}"
              f"   {n / mean / base:10.2f}")  # fmt: skip
