"""The application layer: what the commands do, callable from Python.

The core (``safedrl`` outside ``app/`` and ``cli/``) knows no world and no controller; this
package binds them: :func:`prepare_run` makes its envs with :func:`envs.make_env` (aliases,
cost fields) and its shields' backups with :func:`controllers.make_controller`. The CLI and the
studies call it; a script can too::

    from safedrl.app import compare, evaluate_decider, prepare_run, train
    run = train(prepare_run("ppo", "cartpole", 20_000, seed=0))
    rows = compare("cartpole", ["rule", "ppo"], train_steps=20_000, seeds=3).rows
    print(evaluate_decider("mpc", "drone", episodes=10, options={"horizon": 30}).summary())

It may import ``envs`` and ``controllers``; it does not import ``studies`` or ``safedrl.cli``
(``docs/design.md``, tested in ``tests/test_layout.py``).
"""

from safedrl.app.bind import make_controller, make_env, prepare_run
from safedrl.app.comparisons import Comparison, compare
from safedrl.app.evaluate import evaluate_decider
from safedrl.training import train

__all__ = ["Comparison", "compare", "evaluate_decider", "make_controller", "make_env",
           "prepare_run", "train"]
