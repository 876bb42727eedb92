"""One decider's row of the comparison, pooled over its training seeds."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np

from safedrl.comparison.jobs import SeedOutcome
from safedrl.evaluation import cost_limit, episode_fields
from safedrl.metrics import interactions_to_convergence
from safedrl.stats import bootstrap_ci, censored_median, pooled_expected_cost, pooled_safety


def comparison_row(outcomes: Sequence[SeedOutcome], epsilon: float,
                   thresholds: Sequence[float] = ()) -> dict[str, Any]:
    """One decider's row of the comparison from its evaluations (one per training seed).

    Every field of :meth:`EvalResult.summary` is kept, pooled over the evaluated seeds: ``episodes``
    is the number per seed, ``episodes_total`` = episodes × seeds is the n of violations k/n; the
    bound is the largest per-seed bound. The verdict is the chance constraint's at ``epsilon``,
    or, for an agent trained under the expected-cost constraint, its mean episode cost's
    against its cost_limit (:func:`safedrl.stats.pooled_expected_cost`: the worst seed's
    bound). A seed whose training did not finish (it diverged) has no
    evaluation: it is listed in ``seeds_failed`` and left out of the pooled evaluation, while its
    interactions to convergence are read from the evaluations it made before it stopped (none: not
    reached). ValueError when no seed is left to pool. ``shield_interventions`` is None where no
    shield applies. The decider's diagnostics are kept whole for a single evaluation; over seeds,
    those it declares summed (``safedrl.decider.Decider``) add up, and the row's
    ``diagnostic_columns`` are the ones it asks the table to show. ``interactions`` maps each
    threshold to the median over seeds (None: not reached), with ``interactions_reached`` seeds out
    of ``seeds`` and the per-seed values beside them.
    """
    if not outcomes:
        raise ValueError("comparison_row needs at least one outcome")
    token = outcomes[0].token
    failed = [o for o in outcomes if o.result is None]
    curves = [o.curve for o in outcomes]
    outcomes = [o for o in outcomes if o.result is not None]
    if not outcomes:
        raise ValueError(f"{token}: no seed has an evaluation (every training stopped early)")
    results = [o.result for o in outcomes]
    sizes = {len(r.episodes) for r in results}
    if len(sizes) != 1:
        raise ValueError(f"{token}: seeds were evaluated on different numbers of episodes")
    episodes = [ep for r in results for ep in r.episodes]
    reasons: Counter = Counter()
    for ep in episodes:
        reasons.update(ep.reasons)
    # The worst seed's bound; never Safe while a seed that did not finish is uncertified.
    safety = pooled_safety([(sum(ep.violated for ep in r.episodes), len(r.episodes))
                            for r in results], epsilon, uncertified=len(failed), reasons=reasons)
    # The constraint the agent was trained under (one config, so every seed's is the same)
    # says which verdict the row gets; the mean cost and its interval are there either way.
    constraint = results[0].constraint
    cost = pooled_expected_cost([[ep.cost for ep in r.episodes] for r in results],
                                cost_limit(constraint), uncertified=len(failed))
    returns = np.array([ep.ret for ep in episodes])
    low, high = bootstrap_ci([r.returns for r in results])
    trained = [o.train_seed for o in outcomes if o.train_seed is not None]

    row: dict[str, Any] = {}
    if len(results) == 1:  # a single evaluation keeps all its diagnostics (solve times …)
        row.update(results[0].extra)
    for key in ("kind", "agent", "checkpoint", "shield", "residual"):
        if key in results[0].extra:
            row[key] = results[0].extra[key]
    row.pop("train_seed", None)
    row.pop("run_dir", None)
    for key in dict.fromkeys(k for r in results for k in r.summed_diagnostics):
        if all(isinstance(r.extra.get(key), int) for r in results):
            row[key] = sum(r.extra[key] for r in results)
    row["diagnostic_columns"] = {k: title for r in results
                                 for k, title in r.diagnostic_columns.items()}
    shielded = bool(row.get("shield"))
    row.update({
        "decider": token,
        "env": results[0].env,
        "episodes": sizes.pop(),
        "seeds": len(results),
        "episodes_total": safety.episodes,
        "seed": results[0].seed,
        "train_seeds": trained,
        "seeds_failed": [{"train_seed": o.train_seed, "status": o.info.get("status"),
                          "reason": o.info.get("stop_reason")} for o in failed],
        "return_mean": float(returns.mean()),
        "return_ci_low": low,
        "return_ci_high": high,
        "return_ci95": (high - low) / 2.0,  # half-width, for readers of the single-run format
        "return_ci_method": "two-level bootstrap (seeds, then episodes), percentile",
    })
    row.update(episode_fields(episodes, np.concatenate([r.decision_seconds for r in results]),
                              safety, cost, constraint))
    row["cost_ci_method"] = ("two-level bootstrap (seeds, then episodes), percentile; the "
                             "bound: the largest seed's Student-t upper end")
    row["shield_interventions"] = (sum(ep.shield_interventions for ep in episodes)
                                   if shielded else None)
    if trained:
        row["train_steps"] = outcomes[0].info.get("train_steps")
        row["run_dirs"] = [o.info.get("run_dir") for o in outcomes]
        row["per_seed"] = [{"train_seed": o.train_seed, "return_mean": float(np.mean(r.returns)),
                            "violations": sum(ep.violated for ep in r.episodes),
                            "violation_bound": r.safety(epsilon).bound,
                            "cost_mean": float(np.mean([ep.cost for ep in r.episodes])),
                            "cost_bound": r.cost().bound}
                           for o, r in zip(outcomes, results, strict=True)]
    if thresholds and all(c is not None for c in curves):
        row["interactions"], row["interactions_reached"] = {}, {}
        row["interactions_lower_bound"], row["interactions_per_seed"] = {}, {}
        for th in thresholds:
            key = f"{th:g}"
            per_seed = [interactions_to_convergence([r["step"] for r in c],
                                                    [r["return_mean"] for r in c], th)
                        for c in curves]
            median, reached, at_least = censored_median(per_seed)
            row["interactions"][key] = median
            row["interactions_reached"][key] = reached
            row["interactions_lower_bound"][key] = at_least
            row["interactions_per_seed"][key] = per_seed
    return row
