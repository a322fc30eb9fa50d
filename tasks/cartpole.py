"""Cart-pole tasks: the paper's pybullet ``InvertedPendulumBulletEnv-v0`` and Gymnasium's MuJoCo
``InvertedPendulum-v5``.

Both pay +1 per step for at most 1000 steps and end when the pole tilts too far; both declare a
reward threshold of 950, which is the success rule (mean of the final training window).
"""

from __future__ import annotations

import contextlib
import io
from typing import Any

import gymnasium as gym

from tasks.registry import SuccessRule, TaskSpec, register

__all__ = ["make_cartpole_bullet", "make_cartpole_mujoco"]

#: the failure presets that name a cart-pole label (generic ones live in protocols.failures)
CARTPOLE_PRESETS = {
    # the cart position sensor returns a constant wrong value (the paper's occlusion, by label)
    "occlusion-x": {"mode": "occlusion", "dims": ["x"], "fill": "constant", "value": 0.5},
    # the pole angle is lost for 20% of the steps, in bursts of mean length 5, holding the last
    # reading
    "occlusion-theta-burst": {
        "mode": "occlusion",
        "dims": ["cos_theta", "sin_theta", "theta_dot"],
        "fill": "hold",
        "p": 0.2,
        "burst": 5,
    },
}


def make_cartpole_bullet(max_episode_steps: int = 1000, **kwargs: Any) -> gym.Env:
    """``InvertedPendulumBulletEnv-v0`` from ``pybullet-envs-gymnasium`` (the paper's task)."""
    # pybullet prints its build time and argv on first use: keep stdout for our own output
    with contextlib.redirect_stdout(io.StringIO()):
        import pybullet_envs_gymnasium  # noqa: F401  (registers the env)

        return gym.make(
            "InvertedPendulumBulletEnv-v0", max_episode_steps=max_episode_steps, **kwargs
        )


def make_cartpole_mujoco(max_episode_steps: int = 1000, **kwargs: Any) -> gym.Env:
    """Gymnasium's MuJoCo ``InvertedPendulum-v5``."""
    return gym.make("InvertedPendulum-v5", max_episode_steps=max_episode_steps, **kwargs)


register(
    TaskSpec(
        name="cartpole-bullet",
        description="pybullet InvertedPendulumBulletEnv-v0, the paper's cart-pole (sec. 6.2)",
        factory=make_cartpole_bullet,
        obs_labels=("x", "x_dot", "cos_theta", "sin_theta", "theta_dot"),
        action_size=1,
        max_episode_steps=1000,
        success=SuccessRule(
            threshold=950.0,
            window=30,
            source="env reward_threshold",
            obvious_failure_below=500.0,
            obvious_source=(
                "the paper's 'obvious failures' (section 6.2) read as below half the maximum "
                "score; a second reading, added after the first 10-seed run"
            ),
        ),
        tags=frozenset({"paper", "cartpole", "bullet", "quick"}),
        failure_presets=CARTPOLE_PRESETS,
    )
)

register(
    TaskSpec(
        name="cartpole-mujoco",
        description="Gymnasium MuJoCo InvertedPendulum-v5",
        factory=make_cartpole_mujoco,
        obs_labels=("x", "theta", "x_dot", "theta_dot"),
        action_size=1,
        max_episode_steps=1000,
        success=SuccessRule(threshold=950.0, window=30, source="env reward_threshold"),
        tags=frozenset({"cartpole", "mujoco"}),
        failure_presets={
            "occlusion-x": {"mode": "occlusion", "dims": ["x"], "fill": "constant", "value": 0.5}
        },
    )
)
