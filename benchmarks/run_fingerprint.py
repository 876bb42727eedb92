"""A short run's fingerprint: a hash of what a refactoring must not change.

Trains one agent briefly and prints a hash of its ``metrics.csv`` (without the wall-time
columns), ``episodes.csv`` and ``diagnostics.csv``, with the last evaluation's return. Run it
before and after a change that should keep the numbers (the vector-env loop with one env, the
``--device cpu`` path): the same hash on the same machine means the same run, bit for bit.
The hashes of issue 13's checks, on a 2-core Xeon with AVX-512 (another CPU type may train the
same seed to other numbers, docs/reproducibility.md)::

    python benchmarks/run_fingerprint.py ppo cartpole 3000 n_steps=256      # 4f51251f73a3
    python benchmarks/run_fingerprint.py dqn cartpole 3000 learning_starts=500  # 46d8c5ec84b2
    python benchmarks/run_fingerprint.py trpo cartpole 3000 n_steps=512     # 501306bc9677
    python benchmarks/run_fingerprint.py trace cartpole 2000                # 3b4d2954070e
    python benchmarks/run_fingerprint.py safeguard drone 1200 n_steps=256 shield=rule
                                                                            # 1934cdab407a
    python benchmarks/run_fingerprint.py td3 Pendulum-v1 1200 learning_starts=300
                                                                            # 42d2c8d5756c
    python benchmarks/run_fingerprint.py dqn highway 300 learning_starts=100  # 154afc991526
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import tempfile
from pathlib import Path

from safedrl.app import prepare_run, train


def fingerprint(agent: str, env: str, steps: int, sets: dict[str, str]) -> tuple[str, str]:
    """(hash, last evaluation's return) of a run with seed 0 and 4 evaluations of 2 episodes."""
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "run"
        spec = prepare_run(agent, env, steps, 0, sets, None, out, eval_every=steps // 4,
                           eval_episodes=2, progress=False, tensorboard=False)
        train(spec)
        rows = [{k: v for k, v in r.items() if k not in ("wall_s", "steps_per_s")}
                for r in csv.DictReader(open(out / "metrics.csv"))]
        text = (repr(rows) + (out / "episodes.csv").read_text()
                + (out / "diagnostics.csv").read_text())
    return hashlib.sha1(text.encode()).hexdigest()[:12], rows[-1]["return_mean"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("agent")
    p.add_argument("env")
    p.add_argument("steps", type=int)
    p.add_argument("sets", nargs="*", metavar="KEY=VALUE")
    args = p.parse_args()
    digest, ret = fingerprint(args.agent, args.env, args.steps,
                              dict(s.split("=", 1) for s in args.sets))
    print(args.agent, args.env, digest, ret)


if __name__ == "__main__":
    main()
