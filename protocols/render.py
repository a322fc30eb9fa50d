"""Watch a trained policy: one deterministic episode of a finished run's ``policy.pt``, rendered
headless, with the failure's active steps marked (a red border) and w shown (``fffb render``).

Cart-pole renders with pybullet's software renderer, the snake as a top view drawn from its
bodies' positions (no OpenGL needed for either); dm-control tasks render through MuJoCo, which
needs ``MUJOCO_GL=egl`` or ``osmesa`` and its system library. Encoding is imageio's: ``.gif``
(Pillow) or ``.mp4`` (imageio-ffmpeg's bundled ffmpeg).

:func:`rollout` runs the episode and keeps, per step, w, whether the failure was active, and
the task's extra readings (the snake's true head position and joint stiffness), so figures can
be drawn from it without frames.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocols import failures, store
from protocols import policy as policy_file

__all__ = ["Rollout", "annotate", "rollout", "strip", "write_video"]


@dataclass
class Rollout:
    """One episode of a policy: per step, w (NaN for a method without one), whether a failure
    was active, the snake's head position and stiffness where the task reports them; the frames
    taken (every ``every``-th step) and their step numbers."""

    task: str
    policy: str
    failure: str
    score: float = 0.0
    steps: int = 0
    w: list[float] = field(default_factory=list)
    active: list[bool] = field(default_factory=list)
    head_xy: list[tuple[float, float]] = field(default_factory=list)
    stiffness: list[np.ndarray] = field(default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)
    frame_steps: list[int] = field(default_factory=list)
    #: why the env drew no frames (e.g. a missing renderer), "" when it did
    render_error: str = ""


def rollout(
    run_dir: Path,
    mode: str = "composed",
    failure: Any = "none",
    *,
    seed: int | None = None,
    frames: bool = True,
    every: int = 1,
    at: list[int] | None = None,
    agent=None,
    name: str | None = None,
) -> Rollout:
    """One deterministic episode of ``run_dir``'s trained policy ``mode`` under ``failure`` (a
    preset name or a spec), from the reset seed of the run's first evaluation episode (or
    ``seed``). Frames are taken every ``every`` steps, or at the steps ``at`` only; ``name``
    labels the failure (default: the preset's name, or the spec as JSON)."""
    import tasks
    from protocols.run import eval_seed

    run_dir = Path(run_dir)
    run = json.loads((run_dir / store.SPEC).read_text())["run"]
    if agent is None:
        agent, _ = policy_file.load(run_dir)
    if mode not in agent.modes:
        raise ValueError(f"{type(agent).__name__} has no policy {mode!r}; it has {agent.modes}")
    task = run["task"]
    limit = {"max_episode_steps": run["max_episode_steps"]} if run.get("max_episode_steps") else {}
    options = {"render_mode": "rgb_array"} if frames else {}
    env = failures.make(tasks.make(task, **limit, **options), failure, task=task)
    if name is None:
        name = failure if isinstance(failure, str) else json.dumps(failure)
    out = Rollout(task=task, policy=mode, failure=name)
    wanted = None if at is None else set(at)
    try:
        agent.reset()
        obs, info = env.reset(seed=eval_seed(int(run["seed"]), 0) if seed is None else seed)
        done = False
        while not done:
            action = agent.act(obs, mode=mode, deterministic=True)
            out.w.append(float(getattr(agent, "last_w", float("nan"))))
            obs, reward, terminated, truncated, info = env.step(action)
            out.score += float(reward)
            out.active.append(bool(info.get("failure", {}).get("active", False)))
            if "head_xy" in info:
                out.head_xy.append(tuple(float(v) for v in info["head_xy"]))
            if "stiffness" in info:
                out.stiffness.append(np.asarray(info["stiffness"], dtype=float).copy())
            take = out.steps % every == 0 if wanted is None else out.steps in wanted
            if frames and take and not out.render_error:
                try:
                    frame = env.render()
                except Exception as err:  # a renderer the task's env lacks: the episode goes on
                    out.render_error = f"{type(err).__name__}: {err}"
                    frame = None
                if frame is not None:
                    out.frames.append(np.asarray(frame))
                    out.frame_steps.append(out.steps)
            out.steps += 1
            done = terminated or truncated
    finally:
        env.close()
    return out


def annotate(frame: np.ndarray, text: str, active: bool) -> np.ndarray:
    """The frame with a caption bar above it and, while the failure is active, a red border."""
    from PIL import Image, ImageDraw

    h, w = frame.shape[:2]
    bar = 18
    img = Image.new("RGB", (w, h + bar), (255, 255, 255))
    img.paste(Image.fromarray(np.ascontiguousarray(frame[..., :3])), (0, bar))
    draw = ImageDraw.Draw(img)
    draw.text((4, 3), text, fill=(200, 0, 0) if active else (0, 0, 0))
    if active:
        draw.rectangle([0, bar, w - 1, h + bar - 1], outline=(220, 0, 0), width=4)
    return np.asarray(img)


def _caption(r: Rollout, i: int) -> tuple[str, bool]:
    step = r.frame_steps[i]
    w = r.w[step]
    active = r.active[step]
    parts = [r.policy, f"step {step}"]
    if not np.isnan(w):
        parts.append(f"w {w:.2f}")
    if r.failure != "none":
        parts.append(f"{r.failure}: {'ACTIVE' if active else 'off'}")
    return " | ".join(parts), active


def write_video(r: Rollout, path: Path, fps: int = 30) -> Path:
    """Write the rollout's annotated frames as ``.gif`` or ``.mp4``."""
    import imageio.v2 as imageio

    path = Path(path)
    if path.suffix not in (".gif", ".mp4"):
        raise ValueError(f"--out must end in .gif or .mp4, got {path.name!r}")
    if not r.frames:
        why = f": {r.render_error}" if r.render_error else ""
        raise ValueError(f"the {r.task} env rendered no frames{why}")
    frames = [annotate(f, *_caption(r, i)) for i, f in enumerate(r.frames)]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".gif":
        imageio.mimwrite(path, frames, duration=1000 / fps, loop=0)
    else:  # even sizes for the H.264 encoder
        h, w = (s - s % 2 for s in frames[0].shape[:2])
        with imageio.get_writer(path, fps=fps, codec="libx264", macro_block_size=1) as writer:
            for f in frames:
                writer.append_data(f[:h, :w])
    return path


def strip(r: Rollout) -> np.ndarray:
    """The rollout's annotated frames side by side (one image)."""
    frames = [annotate(f, *_caption(r, i)) for i, f in enumerate(r.frames)]
    height = max(f.shape[0] for f in frames)
    pad = [np.pad(f, ((0, height - f.shape[0]), (0, 4), (0, 0)), constant_values=255)
           for f in frames]  # fmt: skip
    return np.concatenate(pad, axis=1)
