"""Yardstick controllers for the snake task: can stiffness alone steer it, and does seeing the
head's ``y`` help? Measurements and the commands that produce them: ``docs/tasks/snake.md``.

Controllers (scores are episode returns: the sum of ``-|y|`` plus any charge for leaving):

* constant stiffness ``k`` on every joint;
* **profile** (open loop, 24 parameters): ``k_i(t) = sigmoid(a_i + b_i sin(zeta_i(t) + c_i))``
  with the CPG phase ``zeta_i`` read from ``info["cpg_phase"]``;
* **steer** (:class:`SteerPolicy`): a base (a constant or a profile) plus a steering term that
  makes the stiffness asymmetric between the two half-waves of every joint,
  ``base_i + u sin(zeta_i + c)`` (stiffer while the joint bends one way than the other), with
  ``u = clip(u0 + g_y y_bar + g_h h, +-u_max)``. ``g_y = g_h = 0`` is open loop (a fixed bias
  ``u0``); ``g_y`` alone on the current reading (``window=1``) is a memoryless y-feedback,
  the information the FB policy has; ``window`` > 1 averages ``y`` over that many steps (one
  CPG period takes 31 steps) and estimates the heading ``h = dy/dx`` over the window.

Every search is a cross-entropy method (CEM) with common random numbers; each rollout is one
seeded episode, so a seed gives the same table. :data:`CONDITIONS` names the env options
compared (``default`` is the registered task).

    python -m protocols.snake_search --rollouts 300 --seed 0              # constants, profile
    python -m protocols.snake_search --compare default --profile --seed 0 # open loop vs feedback
    python -m protocols.snake_search --compare heading-spread-0.1 --seed 0
    python -m protocols.snake_search --obs-stats                          # observation scales
"""

from __future__ import annotations

import argparse
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from tasks.snake import N_JOINTS, SNAKE_LABELS, make_snake

__all__ = [
    "CONDITIONS",
    "Rollout",
    "SteerPolicy",
    "cem",
    "cem_search",
    "compare",
    "constant_policy",
    "main",
    "profile_policy",
    "rollout",
]

CONSTANTS = (0.0, 0.25, 0.5, 0.75, 1.0)

#: the constants a steering controller may start from (the best of them on the evaluation
#: episodes): at k = 0 or 1 the sigmoid saturates and ``u`` has no authority
STEER_BASES = (0.25, 0.5, 0.75)

#: the clip of the steering term ``u`` (:class:`SteerPolicy`)
U_MAX = 3.0

#: steps in one CPG period (2 pi / u_r / dt = 31.4)
PERIOD_STEPS = 31

_X, _Y = SNAKE_LABELS.index("x"), SNAKE_LABELS.index("y")

Policy = Callable[[np.ndarray, dict], np.ndarray]

#: env options (``SnakeEnv`` keyword arguments) of each candidate condition; ``default`` is the
#: registered task
CONDITIONS: dict[str, dict[str, Any]] = {
    "default": {},
    "no-offset": {"zero_offset": 0.0},
    "offset-0.03": {"zero_offset": 0.03},
    "offset-spread-0.01": {"zero_offset_spread": 0.01},
    "heading-spread-0.1": {"heading_spread": 0.1},
    "friction-asym-0.2": {"mu_lateral_asymmetry": 0.2},
    "goal-6m": {"goal_x": 6.0},
    "goal-6m-heading-spread-0.1": {"goal_x": 6.0, "heading_spread": 0.1},
}


@dataclass(frozen=True)
class Rollout:
    score: float
    steps: int
    final_x: float
    final_y: float
    reached_goal: bool
    left_field: bool


def logit(k: float) -> float:
    """The action that commands stiffness ``k`` (clipped to the action bounds)."""
    k = min(max(k, 1e-6), 1.0 - 1e-6)
    return float(np.clip(np.log(k / (1.0 - k)), -10.0, 10.0))


def constant_policy(k: float) -> Policy:
    action = np.full(N_JOINTS, logit(k), dtype=np.float32)
    return lambda obs, info: action


def profile_policy(params: np.ndarray) -> Policy:
    """``a_i + b_i sin(zeta_i + c_i)`` as the action (the env applies the sigmoid)."""
    a, b, c = np.asarray(params, dtype=float).reshape(3, N_JOINTS)

    def policy(obs: np.ndarray, info: dict) -> np.ndarray:
        return np.clip(a + b * np.sin(info["cpg_phase"] + c), -10.0, 10.0).astype(np.float32)

    return policy


class SteerPolicy:
    """``base(obs, info) + u sin(zeta_i + c)`` with ``u = clip(u0 + g_y y_bar + g_h h, +-u_max)``.

    ``y_bar`` is the mean observed head ``y`` over the last ``window`` steps (``window=1``: the
    current reading, memoryless); ``h`` is the heading ``dy/dx`` of the observed head over the
    last ``window`` steps (0 until the head has moved 2 cm along ``x``; needs ``window`` > 1).
    The controller reads ``x, y`` from the observation, so a failure wrapper corrupts what it
    sees, and the phase from ``info["cpg_phase"]``. Stateful: :func:`rollout` calls
    :meth:`reset` at every episode start.

    >>> p = SteerPolicy(constant_policy(0.5), (1.0, 0.0, 0.0, 0.0))
    >>> p.reset()
    >>> info = {"cpg_phase": np.full(8, np.pi / 2)}
    >>> p(np.zeros(34, np.float32), info).round(3).tolist()  # 0 + 1 sin(pi / 2)
    [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """

    def __init__(
        self,
        base: Policy,
        gains: Sequence[float],
        window: int = 1,
        u_max: float = U_MAX,
        feedback: bool | None = None,
    ):
        self.u0, self.g_y, self.g_h, self.c = (float(g) for g in gains)
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window!r}")
        if window == 1 and self.g_h != 0.0:
            raise ValueError("a heading gain needs window > 1")
        self.base = base
        #: whether this is a feedback controller (by default: it has a y or heading gain)
        self.feedback = (self.g_y != 0.0 or self.g_h != 0.0) if feedback is None else feedback
        self.window = int(window)
        self.u_max = float(u_max)
        self._history: deque[tuple[float, float]] = deque(maxlen=self.window + 1)
        self.last_u = 0.0

    def reset(self) -> None:
        self._history.clear()
        self.last_u = 0.0

    def steering(self, x: float, y: float) -> float:
        """Push the observed ``(x, y)`` and return this step's ``u``."""
        self._history.append((x, y))
        recent = list(self._history)[-self.window :]
        y_bar = sum(p[1] for p in recent) / len(recent)
        heading = 0.0
        if self.g_h != 0.0 and len(self._history) > 1:
            (x0, y0), (x1, y1) = self._history[0], self._history[-1]
            if x1 - x0 > 0.02:
                heading = (y1 - y0) / (x1 - x0)
        u = self.u0 + self.g_y * y_bar + self.g_h * heading
        return min(max(u, -self.u_max), self.u_max)

    def __call__(self, obs: np.ndarray, info: dict) -> np.ndarray:
        u = self.last_u = self.steering(float(obs[_X]), float(obs[_Y]))
        action = self.base(obs, info) + u * np.sin(info["cpg_phase"] + self.c)
        return np.clip(action, -10.0, 10.0).astype(np.float32)


def rollout(env, policy: Policy, seed: int, max_steps: int | None = None) -> Rollout:
    obs, info = env.reset(seed=seed)
    reset = getattr(policy, "reset", None)
    if reset is not None:
        reset()
    score, steps = 0.0, 0
    terminated = truncated = False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(policy(obs, info))
        score += reward
        steps += 1
        if max_steps is not None and steps >= max_steps:
            break
    x, y = info["head_xy"]
    return Rollout(
        score=score,
        steps=steps,
        final_x=float(x),
        final_y=float(y),
        reached_goal=bool(info.get("reached_goal", False)),
        left_field=bool(info.get("left_field", False)),
    )


def evaluate(env, policy: Policy, seeds: list[int]) -> list[Rollout]:
    return [rollout(env, policy, s) for s in seeds]


def summary(rollouts: list[Rollout]) -> str:
    score = np.mean([r.score for r in rollouts])
    sd = np.std([r.score for r in rollouts])
    y = np.mean([abs(r.final_y) for r in rollouts])
    x = np.mean([r.final_x for r in rollouts])
    steps = np.mean([r.steps for r in rollouts])
    goal = sum(r.reached_goal for r in rollouts)
    left = sum(r.left_field for r in rollouts)
    return (
        f"score {score:8.1f} +- {sd:6.1f}   final |y| {y:5.2f} m   x {x:5.2f} m   "
        f"steps {steps:6.0f}   goal {goal}/{len(rollouts)}   left {left}"
    )


def cem(
    env,
    make_policy: Callable[[np.ndarray], Policy],
    mean: np.ndarray,
    std: np.ndarray,
    rollouts: int,
    rng: np.random.Generator,
    population: int = 16,
    elite: int = 4,
    seeds_per_candidate: int = 3,
    verbose: bool = True,
) -> tuple[np.ndarray, float]:
    """CEM over the parameters of ``make_policy`` from ``N(mean, std)``; ``rollouts`` episodes.

    Every candidate of a generation is scored on the same ``seeds_per_candidate`` episodes
    (common random numbers: the outcome depends on the random CPG phase, and shared phases make
    the ranking fair). The spread never falls below ``std / 40``. Returns the final elite mean
    (more robust than the single best candidate) and the best candidate score seen.
    """
    mean = np.array(mean, dtype=float)
    std = np.array(std, dtype=float)
    floor = std / 40.0
    best_score = -np.inf
    used = 0
    generation = 0
    while used + population * seeds_per_candidate <= rollouts:
        candidates = mean + std * rng.standard_normal((population, mean.size))
        seeds = rng.integers(0, 2**31 - 1, seeds_per_candidate).tolist()
        scores = np.array(
            [np.mean([r.score for r in evaluate(env, make_policy(p), seeds)]) for p in candidates]
        )
        used += population * seeds_per_candidate
        order = np.argsort(scores)[::-1][:elite]
        mean = candidates[order].mean(axis=0)
        std = candidates[order].std(axis=0) + floor
        best_score = max(best_score, float(scores[order[0]]))
        generation += 1
        if verbose:
            print(
                f"  generation {generation:2d}: best {scores[order[0]]:8.1f}  "
                f"elite mean {scores[order].mean():8.1f}  ({used} rollouts)",
                flush=True,
            )
    return mean, best_score


def cem_search(
    env,
    rollouts: int,
    rng: np.random.Generator,
    population: int = 16,
    elite: int = 4,
    seeds_per_candidate: int = 3,
    verbose: bool = True,
) -> tuple[np.ndarray, float]:
    """CEM over the 24 profile parameters from ``N(0, 2^2)``; see :func:`cem`."""
    return cem(
        env,
        profile_policy,
        np.zeros(3 * N_JOINTS),
        np.full(3 * N_JOINTS, 2.0),
        rollouts,
        rng,
        population=population,
        elite=elite,
        seeds_per_candidate=seeds_per_candidate,
        verbose=verbose,
    )


# ---- the open-loop vs feedback comparison ----------------------------------------------------

#: the feedback searches: name -> (free gains among u0, g_y, g_h; window; initial spread). The
#: phase shift ``c`` stays 0: ``u sin(zeta_i)`` makes a joint stiffer (u > 0) or softer while
#: it bends to the left (``theta_ref > 0``) than to the right; a free ``c`` makes the search
#: bimodal (``(u, c)`` and ``(-u, c + pi)`` are the same controller) and the elite mean of
#: the two modes cancels.
STEER_SEARCHES: dict[str, tuple[tuple[str, ...], int, dict[str, float]]] = {
    "y": (("u0", "g_y"), 1, {"u0": 1.0, "g_y": 5.0}),
    "y+heading": (("u0", "g_y", "g_h"), PERIOD_STEPS, {"u0": 1.0, "g_y": 5.0, "g_h": 5.0}),
}
_GAINS = ("u0", "g_y", "g_h", "c")


def steer_factory(base: Policy, free: Sequence[str], window: int) -> Callable[..., SteerPolicy]:
    """Parameters (the ``free`` gains, in that order) -> a :class:`SteerPolicy`; the others 0."""

    def make(params: np.ndarray) -> SteerPolicy:
        gains = dict.fromkeys(_GAINS, 0.0)
        gains.update(zip(free, (float(p) for p in params), strict=True))
        feedback = "g_y" in free or "g_h" in free
        return SteerPolicy(base, [gains[g] for g in _GAINS], window=window, feedback=feedback)

    return make


def search_bias(
    env,
    base: Policy,
    rng: np.random.Generator,
    seeds: int = 5,
    coarse: Sequence[float] | None = None,
) -> tuple[SteerPolicy, int]:
    """The best open-loop bias ``u0`` (``base + u0 sin(zeta_i)``) by a grid search: ``coarse``
    (default -2..2 in steps of 0.25, extended up to ``+-U_MAX`` while the best is at an end),
    then steps of 0.05 within 0.25 of the best, each point scored on the same ``seeds``
    episodes. A grid, not CEM: the 1-d score is smooth, and a grid
    cannot stall on a noisy ranking, so the open-loop yardstick is as strong as it can be.
    Returns the controller and the episodes used."""
    seed_list = rng.integers(0, 2**31 - 1, seeds).tolist()
    scores: dict[float, float] = {}

    def score(u0: float) -> float:
        u0 = round(float(u0), 6)
        if u0 not in scores:
            policy = SteerPolicy(base, (u0, 0.0, 0.0, 0.0))
            scores[u0] = _score(evaluate(env, policy, seed_list))
        return scores[u0]

    grid = np.linspace(-2.0, 2.0, 17) if coarse is None else np.asarray(coarse, dtype=float)
    best = max(grid, key=score)
    # a best at the grid's end: extend outward by its step until the best is inside (up to
    # the clip of u, beyond which every bias is the same controller)
    step = float(grid[1] - grid[0]) if grid.size > 1 else 0.0
    while step > 0.0 and best in (grid[0], grid[-1]) and abs(best) + step <= U_MAX + 1e-9:
        grid = np.append(grid, best + step) if best == grid[-1] else np.insert(grid, 0, best - step)
        best = max(grid, key=score)
    fine = np.clip(np.linspace(best - 0.25, best + 0.25, 11), -U_MAX, U_MAX)
    best = max(fine, key=score)
    return SteerPolicy(base, (round(float(best), 6), 0.0, 0.0, 0.0)), len(scores) * seeds


def search_steer(
    env,
    base: Policy,
    kind: str,
    rollouts: int,
    rng: np.random.Generator,
    seeds_per_candidate: int,
    start: dict[str, float] | None = None,
) -> SteerPolicy:
    """CEM over the gains of steering search ``kind`` (:data:`STEER_SEARCHES`). The search
    starts at 0 with the listed spreads, except gains given in ``start`` (a warm start, e.g.
    the open-loop ``u0, c``): those start there with spread 0.3."""
    free, window, spread = STEER_SEARCHES[kind]
    start = start or {}
    make = steer_factory(base, free, window)
    params, _ = cem(
        env,
        make,
        np.array([start.get(g, 0.0) for g in free]),
        np.array([0.3 if g in start else spread[g] for g in free]),
        rollouts,
        rng,
        seeds_per_candidate=seeds_per_candidate,
        verbose=False,
    )
    return make(params)


@dataclass(frozen=True)
class Row:
    """One controller's evaluation: clean, under ``marker-occlusion`` (``None`` for an open-loop
    controller, which does not read ``x, y``), and for a feedback controller its open-loop part
    (the same controller with ``g_y = g_h = 0``)."""

    name: str
    clean: list[Rollout]
    occluded: list[Rollout] | None = None
    open_part: list[Rollout] | None = None
    params: str = ""

    @property
    def feedback(self) -> bool:
        return self.open_part is not None


def _score(rollouts: list[Rollout]) -> float:
    return float(np.mean([r.score for r in rollouts]))


def _cell(rollouts: list[Rollout] | None) -> str:
    if rollouts is None:
        return "= clean"
    s = [r.score for r in rollouts]
    return f"{np.mean(s):.1f} +- {np.std(s):.1f}"


def compare(
    condition: str,
    seed: int = 0,
    eval_episodes: int = 20,
    rollouts: int = 288,
    gain_rollouts: int = 192,
    seeds_per_candidate: int = 4,
    profile: bool = False,
    occlusion: bool = True,
    verbose: bool = True,
    bias_seeds: int = 5,
    bias_grid: Sequence[float] | None = None,
    steer_k: float | None = None,
) -> list[Row]:
    """The yardsticks on condition ``condition`` (a key of :data:`CONDITIONS`), all evaluated on
    the same ``eval_episodes`` seeded episodes; the feedback controllers also under the task's
    ``marker-occlusion`` preset (``occlusion``) and with their feedback off:

    the best constant (chosen on the evaluation episodes); on a base constant (``steer_k``, or
    the best of :data:`STEER_BASES`), the best open-loop bias ``u0`` (:func:`search_bias`) and
    two CEM searches (``gain_rollouts`` episodes each, ``seeds_per_candidate`` per candidate,
    warm-started from that ``u0``): memoryless y-feedback (``u0, g_y``) and y and heading over one
    CPG period (``u0, g_y, g_h``). With ``profile``, also the CEM-searched 24-parameter profile
    (``rollouts`` episodes; the same search as ``main``) and y and heading feedback added to it.
    Each search draws from its own generator (``SeedSequence([seed, i])``; the profile's is
    ``default_rng(seed)``), so a row does not depend on which others run.
    """
    import tasks  # the registry (tasks.make labels the env for the failure wrappers)

    options = CONDITIONS[condition]
    env = tasks.make("snake", **options)
    occluded_env = None
    if occlusion:
        from protocols import failures

        occluded_env = failures.make(tasks.make("snake", **options), "marker-occlusion")
    eval_seeds = [10_000 + seed * 1000 + i for i in range(eval_episodes)]

    def log(text: str) -> None:
        if verbose:
            print(text, flush=True)

    def row(name: str, policy: Policy, params: str = "") -> Row:
        clean = evaluate(env, policy, eval_seeds)
        occluded = open_part = None
        if isinstance(policy, SteerPolicy) and policy.feedback:
            if occluded_env is not None:
                occluded = evaluate(occluded_env, policy, eval_seeds)
            off = SteerPolicy(policy.base, (policy.u0, 0.0, 0.0, policy.c), policy.window)
            open_part = evaluate(env, off, eval_seeds)
        log(f"  {name:28s} {summary(clean)}")
        return Row(name, clean, occluded, open_part, params)

    def search(index: int, base: Policy, kind: str, warm: dict[str, float] | None = None):
        rng = np.random.default_rng([seed, index])
        return search_steer(env, base, kind, gain_rollouts, rng, seeds_per_candidate, warm)

    start = time.perf_counter()
    log(f"condition {condition}: {options or 'the registered task'}")
    constants = {k: evaluate(env, constant_policy(k), eval_seeds) for k in CONSTANTS}
    best_k = max(CONSTANTS, key=lambda k: _score(constants[k]))
    rows = [Row(f"constant k = {best_k:g} (best)", constants[best_k])]
    log(f"  {rows[0].name:28s} {summary(rows[0].clean)}")
    # steering needs a base off the saturated ends (k = 0 or 1 leaves u no authority)
    if steer_k is None:
        steer_k = max(STEER_BASES, key=lambda k: _score(constants[k]))
    base = constant_policy(steer_k)

    rng = np.random.default_rng([seed, 1])
    open_loop, _ = search_bias(env, base, rng, bias_seeds, bias_grid)
    rows.append(row(f"k = {steer_k:g} + u0 sin (1)", open_loop, _gains_text(open_loop)))
    # the feedback searches start from the open-loop bias, so they can only add to it
    warm = {"u0": open_loop.u0}
    for index, kind, name in (
        (2, "y", "k + u(y) sin, memoryless (2)"),
        (3, "y+heading", "k + u(y, h) sin (3)"),
    ):
        policy = search(index, base, kind, warm)
        rows.append(row(name, policy, _gains_text(policy)))

    if profile:
        params, _ = cem_search(env, rollouts, np.random.default_rng(seed), verbose=False)
        text = "a, b, c = " + np.array2string(params.reshape(3, N_JOINTS), precision=2)
        rows.append(row("searched profile (24)", profile_policy(params), text))
        policy = search(4, profile_policy(params), "y+heading")
        rows.append(row("profile + u(y, h) sin (3)", policy, _gains_text(policy)))
    env.close()
    if occluded_env is not None:
        occluded_env.close()
    log(f"  ({time.perf_counter() - start:.0f} s)")
    return rows


def _gains_text(p: SteerPolicy) -> str:
    return f"u0 {p.u0:.2f}  g_y {p.g_y:.2f}/m  g_h {p.g_h:.2f}  window {p.window}"


def verdict(rows: list[Row]) -> str:
    """Best feedback controller against the best open-loop one (the open-loop rows and the
    feedback controllers' open-loop parts), clean and under ``marker-occlusion``."""
    candidates = [(r.name, r.clean) for r in rows if not r.feedback]
    candidates += [(f"{r.name}, feedback off", r.open_part) for r in rows if r.feedback]
    open_name, open_clean = max(candidates, key=lambda c: _score(c[1]))
    best_fb = max((r for r in rows if r.feedback), key=lambda r: _score(r.clean))
    gain = _score(best_fb.clean) - _score(open_clean)
    text = f"best feedback - best open loop = {gain:+.1f} ({best_fb.name} vs {open_name})"
    if best_fb.occluded is not None:
        change = _score(best_fb.occluded) - _score(best_fb.clean)
        text += f"; the feedback's change under marker-occlusion {change:+.1f} (open loop 0)"
    return text


def table(condition: str, rows: list[Row]) -> str:
    """The rows as a Markdown table (as in ``docs/tasks/snake.md``): score (mean +- sd over
    the evaluation episodes), final ``|y|``, steps and goals reached, clean; for a feedback
    controller also the score with its feedback off and under ``marker-occlusion``."""
    header = ("controller", "score", "final \\|y\\|", "steps", "goal", "feedback off", "occluded")
    lines = [header, ("---", "---:", "---:", "---:", "---:", "---:", "---:")]
    for r in rows:
        lines.append(
            (
                r.name,
                _cell(r.clean),
                f"{np.mean([abs(x.final_y) for x in r.clean]):.2f} m",
                f"{np.mean([x.steps for x in r.clean]):.0f}",
                f"{sum(x.reached_goal for x in r.clean)}/{len(r.clean)}",
                _cell(r.open_part) if r.feedback else "-",
                _cell(r.occluded) if r.feedback and r.occluded is not None else "= clean",
            )
        )
    title = f"`{condition}`: {CONDITIONS[condition] or 'the registered task'}"
    return "\n".join([title, "", *("| " + " | ".join(line) + " |" for line in lines)])


def obs_stats(seed: int = 0, episodes: int = 5) -> str:
    """Per-group spread of the observation (constant k = 0.25, the registered task): how large
    ``x`` and ``y`` are beside the joint readings an MLP sees next to them."""
    env = make_snake()
    observations = []
    for i in range(episodes):
        obs, info = env.reset(seed=10_000 + seed * 1000 + i)
        policy = constant_policy(0.25)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(policy(obs, info))
            observations.append(obs)
            done = terminated or truncated
    env.close()
    data = np.array(observations, dtype=float)
    lines = ["group       mean |value|   sd (per dim, mean over the group)"]
    groups = {"theta": 0, "theta_dot": 8, "tau": 16, "k": 24}
    for name, start in groups.items():
        block = data[:, start : start + N_JOINTS]
        lines.append(f"{name:10s}  {np.abs(block).mean():10.3f}   {block.std(axis=0).mean():10.3f}")
    for name, index in (("x", _X), ("y", _Y)):
        column = data[:, index]
        lines.append(f"{name:10s}  {np.abs(column).mean():10.3f}   {column.std():10.3f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=300, help="profile search budget, episodes")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=None, help="10, or 20 with --compare")
    parser.add_argument(
        "--compare",
        nargs="+",
        metavar="CONDITION",
        help=f"open loop vs y-feedback on conditions ({', '.join(CONDITIONS)}, or all)",
    )
    parser.add_argument(
        "--gain-rollouts", type=int, default=192, help="budget of each feedback search (--compare)"
    )
    parser.add_argument(
        "--profile", action="store_true", help="also the 24-parameter profile (--compare)"
    )
    parser.add_argument(
        "--steer-k", type=float, default=None, help="base stiffness of the steering (--compare)"
    )
    parser.add_argument("--no-occlusion", action="store_true", help="skip the occluded eval")
    parser.add_argument("--obs-stats", action="store_true", help="observation scales, then exit")
    args = parser.parse_args(argv)

    if args.obs_stats:
        print(obs_stats(args.seed))
        return
    if args.compare:
        names = list(CONDITIONS) if args.compare == ["all"] else args.compare
        unknown = sorted(set(names) - set(CONDITIONS))
        if unknown:
            parser.error(f"unknown condition(s) {unknown}; known: {', '.join(CONDITIONS)}")
        for name in names:
            rows = compare(
                name,
                seed=args.seed,
                eval_episodes=args.eval_episodes or 20,
                rollouts=args.rollouts,
                gain_rollouts=args.gain_rollouts,
                profile=args.profile,
                occlusion=not args.no_occlusion,
                steer_k=args.steer_k,
            )
            print()
            print(table(name, rows))
            for r in rows:
                if r.params:
                    print(f"  {r.name}: {r.params}")
            print(verdict(rows))
            print(flush=True)
        return

    env = make_snake()
    rng = np.random.default_rng(args.seed)
    eval_seeds = [10_000 + args.seed * 1000 + i for i in range(args.eval_episodes or 10)]

    start = time.perf_counter()
    print(f"constant stiffness, {len(eval_seeds)} episodes each:")
    results = {}
    for k in CONSTANTS:
        results[k] = evaluate(env, constant_policy(k), eval_seeds)
        print(f"  k = {k:4.2f}: {summary(results[k])}")
    best_k = max(CONSTANTS, key=lambda k: np.mean([r.score for r in results[k]]))

    print(f"CEM over k_i = sigmoid(a_i + b_i sin(zeta_i + c_i)), {args.rollouts} rollouts:")
    params, _ = cem_search(env, args.rollouts, rng)
    searched = evaluate(env, profile_policy(params), eval_seeds)
    print(f"  best constant k = {best_k:4.2f}: {summary(results[best_k])}")
    print(f"  searched profile:   {summary(searched)}")
    a, b, c = params.reshape(3, N_JOINTS)
    print("  a =", np.array2string(a, precision=2))
    print("  b =", np.array2string(b, precision=2))
    print("  c =", np.array2string(c, precision=2))
    print(f"({time.perf_counter() - start:.0f} s)")
    env.close()


if __name__ == "__main__":
    main()
