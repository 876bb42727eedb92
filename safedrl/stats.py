"""Every statistic over seeds and episodes that the reports print, in one place.

``safedrl compare`` (:mod:`safedrl.comparison`) and ``safedrl report`` (:mod:`safedrl.survey`)
both call these, so the same runs give the same numbers in both:

- :func:`censored_median`: the one rule for a median over seeds some of which never converged.
- :func:`pooled_safety`: the one rule for a safety verdict over seeds.
- :func:`expected_cost`, :func:`pooled_expected_cost`, :func:`pooled_cost_bounds`: the mean
  episode cost against a limit, the expected-cost constraint's verdict, for one evaluation and
  over seeds (from their episodes, or from each seed's own mean and bound).
- :func:`iqm`, :func:`median`, :func:`bootstrap`, :func:`percentile_interval`: Table 1's
  estimators and their percentile bootstrap over seeds.
- :func:`bootstrap_ci`: the two-level (seeds, then episodes) bootstrap of a mean return.
- :func:`mean_and_ci95`: a Student-t interval for one evaluation's returns.
- :func:`seed_band`: mean, min and max of a training curve over seeds.

A seed that never reached the threshold within its budget is *censored*: it would need more
steps than it was given, so it ranks above every seed that did (as +∞; ``None`` is read as +∞).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any, NamedTuple

import numpy as np

from safedrl.safety import CostSummary, SafetySummary, clopper_pearson_upper

CI_LEVEL = 0.95
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0  # the interval is a function of the data alone: same data, same interval


# ---------------------------------------------------------------------------------------------
# Medians and means over seeds, censored seeds as +inf


def median(values: np.ndarray) -> np.ndarray | float:
    """Median along the last axis (vectorised: the bootstrap's statistic); +inf as soon as a
    censored (+inf) value is among the middle one or two, where it is unknown."""
    return np.median(values, axis=-1)


class CensoredMedian(NamedTuple):
    """A median over seeds: ``value`` None is "not reached"; ``lower_bound`` True is "≥ value"."""

    value: float | None
    reached: int  # seeds that converged
    lower_bound: bool


def censored_median(values: Sequence[float | None]) -> CensoredMedian:
    """The median over seeds, some of them censored (None or +inf): the one rule of every table.

    Sort the seeds with the censored ones last and look at the middle (one value for an odd
    count, two for an even one):

    - no censored value in the middle: the ordinary median;
    - the middle holds a finite value and a censored one (an even count, exactly half
      censored): the median lies somewhere from that finite value up, so the value is returned
      as a lower bound, printed "≥ x";
    - the middle is censored only (more than half the seeds censored): None, "not reached".
    """
    if len(values) == 0:
        raise ValueError("censored_median needs at least one seed")
    x = np.array([math.inf if v is None else float(v) for v in values])
    reached = int(np.isfinite(x).sum())
    point = float(median(x))
    if math.isfinite(point):
        return CensoredMedian(point, reached, False)
    low_middle = float(np.sort(x)[(len(x) - 1) // 2])  # the lower of the middle values
    if math.isfinite(low_middle):
        return CensoredMedian(low_middle, reached, True)
    return CensoredMedian(None, reached, False)


def iqm(values: np.ndarray) -> np.ndarray | float:
    """Interquartile mean along the last axis: drop the lowest and highest ⌊K/4⌋, average the
    rest (scipy.stats.trim_mean(x, 0.25)); +inf when a +inf is among the values kept."""
    v = np.sort(values, axis=-1)
    n = v.shape[-1]
    cut = n // 4
    return np.mean(v[..., cut:n - cut], axis=-1)


def bootstrap(values: Sequence[float], statistics: Sequence[Any], resamples: int,
              rng: np.random.Generator) -> list[tuple[tuple[float, float], np.ndarray]]:
    """Percentile-bootstrap CI (CI_LEVEL) of each statistic over resamples of the values, with
    the replicates; the same resamples serve every statistic."""
    x = np.asarray(values, dtype=float)
    idx = rng.integers(0, len(x), size=(resamples, len(x)))
    out = []
    for stat in statistics:
        reps = np.asarray(stat(x[idx]), dtype=float)
        out.append((percentile_interval(reps), reps))
    return out


def percentile_interval(replicates: np.ndarray) -> tuple[float, float]:
    """The central CI_LEVEL interval of the replicates, read off as order statistics (no
    interpolation, so +inf replicates stay +inf rather than NaN)."""
    s = np.sort(replicates)
    b = len(s)
    alpha = (1.0 - CI_LEVEL) / 2
    lo = s[min(b - 1, int(math.floor(alpha * b)))]
    hi = s[max(0, int(math.ceil((1.0 - alpha) * b)) - 1)]
    return float(lo), float(hi)


# ---------------------------------------------------------------------------------------------
# Returns


def bootstrap_ci(groups: Sequence[Sequence[float]], level: float = CI_LEVEL,
                 resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED
                 ) -> tuple[float, float]:
    """Percentile interval of the mean by a two-level bootstrap: seeds, then episodes.

    ``groups`` holds one list of episode returns per training seed. The returns of one seed
    come from one policy and those of another seed from another, so the pooled returns are not
    independent draws: a t-interval over all of them would ignore the spread between seeds and
    be too narrow. Each resample draws the seeds with replacement (the spread between seeds),
    then the episodes of each drawn seed with replacement (the spread within one policy), and
    takes the mean. With one group it is the ordinary bootstrap over episodes. With few seeds
    it can only show the spread among the seeds that were run, so it remains optimistic: more
    seeds, not more episodes, narrow it honestly. NaN when there is a single return.
    """
    arrays = [np.asarray(g, dtype=np.float64) for g in groups]
    if not arrays or any(len(a) == 0 for a in arrays):
        raise ValueError("bootstrap_ci needs at least one return in every group")
    if sum(len(a) for a in arrays) < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    k = len(arrays)
    means = np.empty(resamples)
    chunk = max(1, 2_000_000 // sum(len(a) for a in arrays))  # bounded memory per step
    for lo in range(0, resamples, chunk):
        b = min(chunk, resamples - lo)
        picks = rng.integers(k, size=(b, k))
        sums = np.zeros(b)
        counts = np.zeros(b)
        for g, arr in enumerate(arrays):
            times = (picks == g).sum(axis=1)  # how often seed g was drawn in each resample
            for t in range(1, int(times.max()) + 1):
                rows = np.nonzero(times >= t)[0]
                draws = arr[rng.integers(len(arr), size=(len(rows), len(arr)))]
                sums[rows] += draws.sum(axis=1)
                counts[rows] += len(arr)
        means[lo:lo + b] = sums / counts
    alpha = (1.0 - level) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    return float(low), float(high)


def mean_and_ci95(values: Iterable[float]) -> tuple[float, float]:
    """Sample mean and the half-width of its Student-t 95 % confidence interval."""
    from scipy.stats import t

    xs = [float(v) for v in values]
    n = len(xs)
    if n == 0:
        return math.nan, math.nan
    mean = sum(xs) / n
    if n == 1:
        return mean, math.nan
    var = sum((x - mean) ** 2 for x in xs) / (n - 1)
    return mean, float(t.ppf(0.975, n - 1) * math.sqrt(var / n))


def seed_band(curves: Sequence[Sequence[Mapping[str, float]]], key: str
              ) -> tuple[list[float], list[float], list[float], list[float]]:
    """(steps, mean, min, max) of ``key`` over seeds at the evaluation steps they all have."""
    common = set.intersection(*({r["step"] for r in c} for c in curves)) if curves else set()
    steps = sorted(common)
    if not steps:
        return [], [], [], []
    by_step = [{r["step"]: r[key] for r in c} for c in curves]
    table = np.array([[values[s] for s in steps] for values in by_step], dtype=np.float64)
    return (steps, table.mean(axis=0).tolist(), table.min(axis=0).tolist(),
            table.max(axis=0).tolist())


# ---------------------------------------------------------------------------------------------
# Safety over seeds


def pooled_safety(per_seed: Sequence[tuple[int, int]], epsilon: float, uncertified: int = 0,
                  reasons: Mapping[str, int] | None = None) -> SafetySummary:
    """The safety of one decider over its seeds, from (violations, episodes) per seed.

    k/n are summed over the seeds, but the seeds replay the same episode seeds, so the N × K
    episodes are not independent draws and a bound on the pooled k/n would claim more than was
    shown. Each seed's own Clopper–Pearson bound is valid for its trained policy: the bound is
    the worst (largest) seed's, so "Safe" means every seed was certified. ``uncertified`` seeds
    (training did not finish, or no evaluation) were never certified: while there is one the
    verdict is never Safe. ValueError without any evaluated seed.
    """
    if not per_seed:
        raise ValueError("pooled_safety needs at least one evaluated seed")
    k = sum(vk for vk, _ in per_seed)
    n = sum(vn for _, vn in per_seed)
    bound = max(clopper_pearson_upper(vk, vn) for vk, vn in per_seed)
    safe = bound <= epsilon and not uncertified
    return SafetySummary(n, k, k / n, bound, safe, epsilon, dict(reasons or {}))


def expected_cost(costs: Sequence[float], limit: float) -> CostSummary:
    """One evaluation's mean episode cost with its Student-t 95 % interval
    (:func:`mean_and_ci95`), whose upper end is the bound the verdict reads.

    A t-interval trusts the spread it saw: episode costs that never varied (all 0) give a
    zero-width interval, so such an evaluation is judged by its mean alone.
    """
    mean, half = mean_and_ci95(costs)
    return CostSummary(len(costs), mean, mean - half, mean + half, mean + half, mean, limit)


def pooled_expected_cost(per_seed: Sequence[Sequence[float]], limit: float,
                         uncertified: int = 0) -> CostSummary:
    """The mean episode cost of one decider over its seeds, from the episode costs per seed.

    The interval shown is the two-level bootstrap (:func:`bootstrap_ci`), as for returns; the
    verdict reads the worst seed (:func:`pooled_cost_bounds` of the seeds' own t-intervals):
    "Safe" means every seed was shown within the limit, as :func:`pooled_safety` does for the
    chance constraint. ``uncertified`` seeds keep it from Safe. ValueError without any
    evaluated seed.
    """
    if not per_seed:
        raise ValueError("pooled_expected_cost needs at least one evaluated seed")
    each = [expected_cost(costs, limit) for costs in per_seed]
    worst = pooled_cost_bounds([(s.episodes, s.mean, s.bound) for s in each], limit,
                               uncertified)
    low, high = bootstrap_ci(per_seed)
    return replace(worst, ci_low=low, ci_high=high)


def pooled_cost_bounds(per_seed: Sequence[tuple[int, float, float]], limit: float,
                       uncertified: int = 0) -> CostSummary:
    """The expected-cost verdict over seeds from each seed's (episodes, mean episode cost,
    bound): the one rule :func:`pooled_expected_cost` and ``safedrl report`` (which reads each
    seed's ``certify.json``, a summary without its episodes) share.

    The mean is that of every episode; the bound is the largest seed's (NaN when some seed has
    none: one episode, or only a mean was recorded), ``worst_mean`` the largest seed's mean.
    The interval is left unknown (NaN): over seeds it is the bootstrap, which needs the
    episodes. ValueError without any seed.
    """
    if not per_seed:
        raise ValueError("pooled_cost_bounds needs at least one evaluated seed")
    n = sum(k for k, _, _ in per_seed)
    mean = sum(k * m for k, m, _ in per_seed) / n
    bounds = [float(b) for _, _, b in per_seed]
    # NaN bounds must not be lost by max(): they make the pooled bound NaN (never Safe).
    bound = math.nan if any(math.isnan(b) for b in bounds) else max(bounds)
    # A seed whose mean was not recorded cannot hide another's above the limit.
    means = [m for _, m, _ in per_seed if not math.isnan(m)]
    return CostSummary(n, mean, math.nan, math.nan, bound, max(means, default=math.nan),
                       limit, uncertified)
