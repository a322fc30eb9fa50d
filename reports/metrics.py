"""Pure functions over small arrays: the numbers behind the report's tables and figures.

One array shape throughout: a **curve matrix** is a float array ``(num_runs, num_episodes)``, row
``i`` the per-episode values of run ``i`` (score, w, d, ...), NaN after the last episode of a run
that stopped early (a diverged run). A 1-D ``scores`` array is one run's curve.

* ``valid`` - a run's curve without its NaN tail
* ``tail_mean`` - mean of the final ``window`` values of a curve (the success window)
* ``first_reach`` - episodes trained when the rolling ``window`` mean first reaches a threshold
* ``first_collapse`` - episodes trained when, after reaching it, that mean falls below half
* ``mean_band`` - per-episode mean over runs with a 95% t-interval
* ``bootstrap_band`` - per-episode mean over runs with a percentile-bootstrap interval (the
  figures' bands)
* ``peak_of_mean`` - max over episodes of the across-run mean
* ``ratio_of_means`` - mean(x) / mean(y), NaN when undefined
* ``relative_score`` - a score relative to its clean score, NaN unless the clean score is positive
* ``mean_change`` - mean(score - clean score), for scores of any sign
* ``wilson`` - the Wilson score interval of a proportion (success rates)
* ``Severity``, ``severity``, ``name_severity`` - the severity of a one-layer failure

IQM, bootstrap intervals and probability of improvement are rliable's (``reports._rliable``).
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

__all__ = [
    "SEVERITY_PARAM",
    "Severity",
    "bootstrap_band",
    "first_collapse",
    "first_reach",
    "mean_band",
    "mean_change",
    "name_severity",
    "peak_of_mean",
    "ratio_of_means",
    "relative_score",
    "severity",
    "tail_mean",
    "valid",
    "wilson",
]


def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k / n (95% by default; NaN for n = 0).

    >>> [round(x, 3) for x in wilson(5, 10)]
    [0.237, 0.763]
    >>> [round(x, 3) for x in wilson(0, 10)]
    [0.0, 0.278]
    """
    if n == 0:
        return math.nan, math.nan
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def valid(scores: np.ndarray) -> np.ndarray:
    """The curve up to its first NaN (a run's recorded episodes).

    >>> valid(np.array([1.0, 2.0, np.nan])).tolist()
    [1.0, 2.0]
    """
    x = np.asarray(scores, dtype=float).reshape(-1)
    nan = np.flatnonzero(np.isnan(x))
    return x[: nan[0]] if nan.size else x


def tail_mean(scores: np.ndarray, window: int) -> float:
    """Mean of the final ``window`` recorded values (fewer if the run is shorter; NaN if empty).

    >>> round(tail_mean(np.array([0.0, 1000, 950, 950]), 3), 2)
    966.67
    """
    x = valid(scores)[-window:]
    return float(x.mean()) if x.size else math.nan


def first_reach(scores: np.ndarray, threshold: float, window: int) -> int | None:
    """Episodes trained when the mean of the last ``window`` episodes first reaches
    ``threshold`` (full windows only); None if it never does.

    >>> first_reach(np.array([0.0, 10, 10, 10]), 10, 2)
    3
    >>> first_reach(np.array([0.0, 10, 0, 10]), 10, 2) is None
    True
    """
    x = valid(scores)
    if x.size < window:
        return None
    rolling = np.convolve(x, np.ones(window) / window, mode="valid")
    hit = np.flatnonzero(rolling >= threshold - 1e-9 * max(1.0, abs(threshold)))
    return int(hit[0] + window) if hit.size else None


def first_collapse(scores: np.ndarray, threshold: float, window: int) -> int | None:
    """Episodes trained when, after the trailing ``window`` mean first reached ``threshold``,
    it first falls below half of it (a late collapse); None if it never does (or never reached).

    >>> first_collapse(np.array([0.0] * 5 + [1000.0] * 10 + [100.0] * 10), 950, 5)
    18
    """
    x = valid(scores)
    reached = first_reach(x, threshold, window)
    if reached is None:
        return None
    trailing = np.convolve(x, np.ones(window) / window, mode="valid")  # [j]: episodes j..j+w-1
    after = np.flatnonzero(trailing[reached - window + 1 :] < threshold / 2)
    return int(after[0] + reached + 1) if after.size else None


def bootstrap_band(
    curves: np.ndarray, level: float = 0.95, reps: int = 1000, seed: int = 0
) -> tuple[np.ndarray, ...]:
    """Per-episode ``(mean, low, high, n)`` over the runs of a curve matrix: the mean of the runs
    that reached the episode and the percentile-bootstrap ``level`` interval of that mean
    (resampling runs; a fixed seed, so a report is reproducible). The interval stays inside the
    runs' range (a t-band over 3 runs can reach impossible values, such as a negative distance);
    NaN where fewer than 2 runs reached the episode.

    >>> m, lo, hi, n = bootstrap_band(np.array([[1.0, 2.0], [3.0, np.nan]]))
    >>> m.tolist(), n.tolist(), bool(1.0 <= lo[0] <= hi[0] <= 3.0), bool(np.isnan(lo[1]))
    ([2.0, 2.0], [2, 1], True, True)
    """
    x = np.asarray(curves, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"curves must be (num_runs, num_episodes), got shape {x.shape}")
    n = np.sum(~np.isnan(x), axis=0)
    import warnings

    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN resamples: NaN, as wanted
        mean = np.where(n > 0, np.nansum(x, axis=0) / np.maximum(n, 1), np.nan)
        idx = np.random.default_rng(seed).integers(0, x.shape[0], size=(reps, x.shape[0]))
        boot = np.nanmean(x[idx], axis=1)  # [reps, episodes]; NaN runs left out of a resample
        alpha = (1.0 - level) / 2.0
        lo, hi = np.nanquantile(boot, [alpha, 1.0 - alpha], axis=0)
    ok = n >= 2
    return mean, np.where(ok, lo, np.nan), np.where(ok, hi, np.nan), n


def mean_band(curves: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, ...]:
    """Per-episode ``(mean, low, high, n)`` over the runs of a curve matrix: the mean of the runs
    that reached the episode and its ``level`` t-interval (NaN where fewer than 2 runs did).

    >>> m, lo, hi, n = mean_band(np.array([[1.0, 2.0], [3.0, np.nan]]))
    >>> m.tolist(), n.tolist(), bool(np.isnan(lo[1]))
    ([2.0, 2.0], [2, 1], True)
    """
    x = np.asarray(curves, dtype=float)
    if x.ndim != 2:
        raise ValueError(f"curves must be (num_runs, num_episodes), got shape {x.shape}")
    n = np.sum(~np.isnan(x), axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.nansum(x, axis=0) / np.maximum(n, 1), np.nan)
        dev = np.where(np.isnan(x), 0.0, x - mean)
        sd = np.sqrt(np.sum(dev**2, axis=0) / np.maximum(n - 1, 1))
        half = stats.t.ppf(0.5 + level / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1))
    half = np.where(n >= 2, half, np.nan)
    return mean, mean - half, mean + half, n


def peak_of_mean(curves: np.ndarray) -> float:
    """Max over episodes of the across-run mean (NaN for no runs).

    >>> peak_of_mean(np.array([[0.5, 1.0, 0.7], [0.5, 0.8, 0.7]]))
    0.9
    """
    mean = mean_band(curves)[0] if np.asarray(curves).size else np.array([])
    mean = mean[~np.isnan(mean)]
    return float(mean.max()) if mean.size else math.nan


def ratio_of_means(x: np.ndarray, y: np.ndarray) -> float:
    """mean(x) / mean(y); NaN when either is empty or mean(y) is 0.

    >>> ratio_of_means(np.array([1.0, 3.0]), np.array([4.0]))
    0.5
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    if not x.size or not y.size or y.mean() == 0:
        return math.nan
    return float(x.mean() / y.mean())


def relative_score(score: np.ndarray, clean: np.ndarray) -> float:
    """mean(score) / mean(clean) where the mean clean score is positive, else NaN: with a
    negative clean score (a cost, the snake's) the ratio reads backwards.

    >>> relative_score(np.array([450.0]), np.array([900.0]))
    0.5
    >>> relative_score(np.array([-3.0]), np.array([-1.0]))
    nan
    """
    clean = np.asarray(clean, dtype=float)
    if not clean.size or not clean.mean() > 0:
        return math.nan
    return ratio_of_means(score, clean)


def mean_change(score: np.ndarray, clean: np.ndarray) -> float:
    """mean(score) - mean(clean): how much a failure costs, for scores of any sign; NaN when
    either is empty.

    >>> mean_change(np.array([-3.0, -1.0]), np.array([-1.0]))
    -1.0
    """
    score, clean = np.asarray(score, dtype=float), np.asarray(clean, dtype=float)
    if not score.size or not clean.size:
        return math.nan
    return float(score.mean() - clean.mean())


#: the parameter that measures a failure mode's severity (bigger is worse)
SEVERITY_PARAM = {
    "delay": "steps",
    "packet_loss": "p",
    "noise": "std",
    "stuck": "p",
    "occlusion": "p",
}


@dataclass(frozen=True)
class Severity:
    #: failures with the same family differ only by ``value``: one curve
    family: str
    param: str
    value: float


def severity(layers: list[dict[str, Any]]) -> Severity | None:
    """The severity of a normalized failure spec with one layer whose severity parameter is a
    number; None otherwise (no failure, composed failures, random delays, window occlusions).

    >>> severity([{"mode": "delay", "steps": 3}])
    Severity(family='delay', param='steps', value=3.0)
    >>> severity([{"mode": "packet_loss", "p": 0.1, "burst": None, "fill": "hold"}]).family
    'packet_loss (fill="hold")'
    >>> severity([{"mode": "delay", "steps": [1, 5]}]) is None
    True
    """
    if len(layers) != 1:
        return None
    layer = dict(layers[0])
    mode = layer.pop("mode", None)
    param = SEVERITY_PARAM.get(mode)
    value = layer.pop(param, None) if param else None
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    rest = ", ".join(f"{k}={json.dumps(v)}" for k, v in sorted(layer.items()) if v is not None)
    return Severity(family=f"{mode} ({rest})" if rest else mode, param=param, value=float(value))


_NAMED = (
    (re.compile(r"^delay-(\d+)$"), "delay", "steps", 1.0),
    (re.compile(r"^loss-(\d+)$"), "packet_loss", "p", 0.01),
    (re.compile(r"^noise-(\d+(?:\.\d+)?)$"), "noise", "std", 1.0),
)


def name_severity(name: str) -> Severity | None:
    """Severity parsed from a preset name (``delay-3``, ``loss-10``, ``noise-0.1``), for stores
    whose run specs lack the failure's spec.

    >>> name_severity("loss-30")
    Severity(family='packet_loss (from names)', param='p', value=0.3)
    """
    for pattern, mode, param, scale in _NAMED:
        m = pattern.match(name)
        if m:
            return Severity(
                family=f"{mode} (from names)",
                param=param,
                value=round(float(m.group(1)) * scale, 12),
            )
    return None
