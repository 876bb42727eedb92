"""Comparing deciders on the same seeded episodes, with several training seeds per agent.

Every decider is evaluated on the same N episodes (episode i reset with ``seed + i``): each
controller and checkpoint once, each agent once per training seed, behind its shield if its
config has one.

- :mod:`~safedrl.comparison.jobs`: train and certify one seed (:func:`train_and_certify`, also
  the studies' trial), evaluate a fixed decider, run the jobs in processes;
- :mod:`~safedrl.comparison.row`: :func:`comparison_row` pools one decider's evaluations: return
  with a 95 % interval over seeds and episodes, violations k/n with the worst seed's
  Clopper–Pearson bound (:func:`safedrl.stats.pooled_safety`), decision times, the counts the
  decider declares summed, shield interventions, interactions to convergence (median over
  seeds, :func:`safedrl.stats.censored_median`);
- :mod:`~safedrl.comparison.tables` and :mod:`~safedrl.comparison.figures`: what is printed,
  written and drawn of those rows.

:func:`safedrl.app.compare` puts them together for ``safedrl compare``.
"""

from safedrl.comparison.jobs import (
    SeedOutcome,
    TrainJob,
    evaluate_fixed,
    run_training,
    train_and_certify,
)
from safedrl.comparison.row import comparison_row

__all__ = ["SeedOutcome", "TrainJob", "comparison_row", "evaluate_fixed", "run_training",
           "train_and_certify"]
