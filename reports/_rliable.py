"""rliable, imported and called reproducibly.

* ``iqm_intervals`` - IQM and its 95% stratified-bootstrap interval per key
  (``rliable.library.get_interval_estimates`` with ``rliable.metrics.aggregate_iqm``)
* ``poi_intervals`` - probability of improvement and its interval per pair of keys
  (``rliable.metrics.probability_of_improvement``)
* ``pinned_global_rng`` - seed numpy's global RNG for a block, then restore its state

Every array is ``(num_runs, num_tasks)``, as rliable expects. rliable's bootstrap draws its
resampling indices from numpy's *global* RNG (``np.random.choice`` in ``update_indices``): the
``random_state`` it is given does not reach them. So each call runs inside
:func:`pinned_global_rng` with a seed derived from the report seed and the key, which makes two
reports of one store identical and keeps one method's interval unchanged when another method is
added; the caller's global RNG state is restored afterwards.

The statistics themselves are computed here, as rliable defines them but without scipy's
per-call overhead (a table's intervals call them some 10^4 times): :func:`iqm` is
``rliable.metrics.aggregate_iqm`` (``scipy.stats.trim_mean`` at 0.25 over all scores, the same
partition and the same mean) and :func:`probability_of_improvement` is
``rliable.metrics.probability_of_improvement`` (the Mann-Whitney U statistic over ``n * m``,
counted pairwise: ``#(x > y) + #(x == y) / 2`` is what the rank sum gives, exactly, for these
sample sizes). ``tests/test_reports.py`` checks both against rliable's own.

rliable 1.2.0 needs ``arch < 8``, and arch 7.2 does not import under pandas 3, so
``constraints.txt`` pins pandas 2.3.
"""

from __future__ import annotations

import contextlib
import importlib
import warnings
import zlib
from collections.abc import Iterator, Mapping
from types import ModuleType

import numpy as np

__all__ = [
    "DEFAULT_REPS",
    "iqm",
    "iqm_intervals",
    "pinned_global_rng",
    "poi_intervals",
    "probability_of_improvement",
    "rliable",
]

#: bootstrap replications (rliable's default is 50000: minutes for a table; 2000 gives intervals
#: stable to about the second significant digit)
DEFAULT_REPS = 2000


def _import() -> tuple[ModuleType, ModuleType]:
    return importlib.import_module("rliable.library"), importlib.import_module("rliable.metrics")


def rliable() -> tuple[ModuleType, ModuleType]:
    """``(rliable.library, rliable.metrics)``, imported once."""
    global _MODULES
    if _MODULES is None:
        _MODULES = _import()
    return _MODULES


_MODULES: tuple[ModuleType, ModuleType] | None = None


def _key_seed(seed: int, key: str) -> int:
    return (int(seed) * 1_000_003 + zlib.crc32(key.encode())) % 2**32


@contextlib.contextmanager
def pinned_global_rng(seed: int) -> Iterator[None]:
    """Seed numpy's global RNG inside the block; restore the caller's state on exit."""
    state = np.random.get_state()  # noqa: NPY002  (rliable draws from the global RNG)
    np.random.seed(seed)  # noqa: NPY002
    try:
        yield
    finally:
        np.random.set_state(state)  # noqa: NPY002


def iqm(scores: np.ndarray) -> float:
    """Interquartile mean over all runs and tasks (rliable's ``aggregate_iqm``; NaN when empty)."""
    a = np.asarray(scores, dtype=float).ravel()
    if not a.size:
        return float("nan")
    low = int(0.25 * a.size)
    high = a.size - low
    return float(np.mean(np.partition(a, (low, high - 1))[low:high]))


def probability_of_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """P(X > Y) per task (ties count one half), averaged over tasks (rliable's
    ``probability_of_improvement``; ``x`` and ``y`` are ``(num_runs, num_tasks)``)."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    per_task = []
    for j in range(x.shape[1]):
        a, b = x[:, j], y[:, j]
        if np.array_equal(a, b):
            per_task.append(0.5)
            continue
        greater = np.count_nonzero(a[:, None] > b[None, :])
        ties = np.count_nonzero(a[:, None] == b[None, :])
        per_task.append((greater + 0.5 * ties) / (a.size * b.size))
    return float(np.mean(per_task))


def _estimate(key: str, data, func, *, reps: int, seed: int) -> tuple[float, float, float]:
    library, _ = rliable()
    s = _key_seed(seed, key)
    with pinned_global_rng(s), warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)  # arch: random_state is deprecated
        point, interval = library.get_interval_estimates(
            {key: data}, func, reps=reps, random_state=np.random.RandomState(s)
        )
    lo, hi = np.asarray(interval[key], dtype=float).reshape(2)
    return float(np.asarray(point[key]).reshape(-1)[0]), float(lo), float(hi)


def iqm_intervals(
    scores: Mapping[str, np.ndarray], *, reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """``{key: (iqm, low, high)}`` for each ``(num_runs, num_tasks)`` array (95% interval)."""

    def func(x: np.ndarray) -> np.ndarray:
        return np.array([iqm(x)])

    return {
        k: _estimate(k, np.asarray(v, dtype=float), func, reps=reps, seed=seed)
        for k, v in scores.items()
        if np.asarray(v).size
    }


def poi_intervals(
    pairs: Mapping[str, tuple[np.ndarray, np.ndarray]], *, reps: int = DEFAULT_REPS, seed: int = 0
) -> dict[str, tuple[float, float, float]]:
    """``{key: (P(X > Y), low, high)}`` for each pair ``(X, Y)`` of ``(num_runs, num_tasks)``
    arrays (runs of X and Y resampled independently, as rliable does)."""

    def func(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.array([probability_of_improvement(x, y)])

    return {
        k: _estimate(k, [np.asarray(x, float), np.asarray(y, float)], func, reps=reps, seed=seed)
        for k, (x, y) in pairs.items()
        if np.asarray(x).size and np.asarray(y).size
    }
