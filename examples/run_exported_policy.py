"""Run an exported policy (``fffb export RUN --policy ff --out ff.pt``) in a 50 Hz control loop.

The module needs torch only; here the pybullet cart-pole stands in for the robot:

    python examples/run_exported_policy.py ff.pt [--steps 500]
"""

import argparse
import time

import torch

import tasks  # the stand-in robot; a real controller reads its sensors instead

parser = argparse.ArgumentParser()
parser.add_argument("policy")
parser.add_argument("--steps", type=int, default=500)
args = parser.parse_args()

policy = torch.jit.load(args.policy)
env = tasks.make("cartpole-bullet")
obs, _ = env.reset(seed=0)
policy.reset()  # an episode start: the ESN state h^a = 0
period, total, tick = 1.0 / 50, 0.0, time.perf_counter()
for _ in range(args.steps):
    action = policy(torch.as_tensor(obs))  # the FF policy ignores it: policy(None) works too
    obs, reward, terminated, truncated, _ = env.step(action.numpy())
    total += reward
    if terminated or truncated:
        obs, _ = env.reset()
        policy.reset()
    tick += period
    time.sleep(max(0.0, tick - time.perf_counter()))  # hold the 50 Hz rate
print(f"{args.steps} steps at 50 Hz, return {total:.1f}")
