"""Reading run folders: every finished training run under one folder, the diverged ones, and
what was passed over.

A run folder holds ``summary.json`` (written by the training loop), optionally ``config.json``
(the resolved agent config, its preset and evaluation interval) and ``certify.json`` (N seeded
episodes, from ``safedrl compare`` or a study trial). Nothing here computes a statistic.

Which runs count, as in ``safedrl compare``: a finished run counts everywhere; a *diverged* run
is a result (the agent's training broke down), so it counts in Table 1 with the interactions to
convergence of the evaluations it made before it stopped (not reached: censored at its budget)
and, having nothing left to certify, as an uncertified seed in Table 2. An interrupted or pruned
run is unfinished work, not a result: it is left out (``safedrl compare`` never pools one
either: a Ctrl-C stops the whole comparison, and only studies prune), named in its cell.

A run trained under the expected-cost constraint (its config's ``constraint``, else its
``certify.json``'s) is judged by it, so it is its own row: its agent is labelled with the
constraint, ``safeguard (E[cost] ≤ 25)``, and never pooled with chance-constrained seeds.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from safedrl.errors import UsageError
from safedrl.safety import Constraint


@dataclass(frozen=True)
class Run:
    """What one finished (or diverged) training run measured."""

    path: Path
    agent: str  # the agent's name, with "[preset]" when it ran under a preset
    env: str  # the env's label: its alias when the caller knows one
    seed: int
    steps_done: int
    budget: int
    threshold: float | None
    interactions: int | None  # None: not reached (or no threshold)
    final_eval: Mapping[str, Any] | None
    certify: Mapping[str, Any] | None
    config: Mapping[str, Any] | None = None  # the resolved agent config, when config.json is there
    eval_every: int | None = None  # steps between evaluations: the resolution of `interactions`
    status: str = "finished"  # or "diverged" (Scan.diverged): counted in Table 1 only
    # The expected-cost constraint it was trained under and is judged by; None: the chance one
    constraint: Constraint | None = None


@dataclass
class Scan:
    """The runs found under a folder, and what was passed over and why."""

    root: Path
    runs: list[Run]  # the finished runs
    skipped: Counter = field(default_factory=Counter)  # reason → count
    warnings: list[str] = field(default_factory=list)
    # (agent, env) → status → count of the readable runs skipped, so a cell whose runs all
    # diverged says so instead of "not run", and a cell that lost some seeds shows it
    excluded: dict[tuple[str, str], Counter] = field(default_factory=dict)
    # The diverged runs among those skipped and excluded (their safety is never certified), read
    # all the same: their interactions to convergence count in Table 1, as in `safedrl compare`
    diverged: list[Run] = field(default_factory=list)

    @property
    def found(self) -> int:
        return len(self.runs) + sum(self.skipped.values())

    def describe(self) -> str:
        line = f"{len(self.runs)} finished run(s) under {self.root}"
        if self.skipped:
            reasons = ", ".join(f"{n} {why}" for why, n in sorted(self.skipped.items()))
            line += f"; skipped {sum(self.skipped.values())} of {self.found}: {reasons}"
        if self.diverged:
            line += ("; a diverged run counts in Table 1 (with the evaluations made before it "
                     "stopped) where its cell has a finished run, and as an uncertified seed in "
                     "Table 2")
        return line


OPTIONS_OPEN = " ["  # a column of a world with env options: "swarm [action_mode=position]"


def world_of(column: str) -> str:
    """The world a report column is of, its env options apart."""
    return column.split(OPTIONS_OPEN, 1)[0]


def _read_json(path: Path) -> Any:
    with open(path) as fh:
        return json.load(fh)


def eval_counts(d: Any) -> tuple[int, int] | None:
    """(episodes, violations) of an evaluation dict, or None when they are not usable."""
    if not isinstance(d, Mapping):
        return None
    try:
        n, k = d["episodes"], d["violations"]
    except KeyError:
        return None
    if isinstance(n, float) and n.is_integer():  # rows read back from metrics.csv are floats
        n = int(n)
    if isinstance(k, float) and k.is_integer():
        k = int(k)
    if not (isinstance(n, int) and isinstance(k, int)) or n <= 0 or not 0 <= k <= n:
        return None
    return n, k


def expected_cost_constraint(config: Any, certify_path: Path) -> Constraint | None:
    """The expected-cost constraint a run was trained under: from its resolved config, or,
    without one, from the constraint its ``certify.json`` was judged by; None for the chance
    constraint (and for an agent that has none)."""
    source: Any = config if isinstance(config, Mapping) and "constraint" in config else None
    if source is None and certify_path.is_file():
        try:
            source = _read_json(certify_path)
        except (OSError, ValueError):
            return None  # unreadable: said where certify.json is read
    if not isinstance(source, Mapping) or source.get("constraint") != "expected_cost":
        return None
    try:
        return Constraint("expected_cost", float(source["cost_limit"]))
    except (KeyError, TypeError, ValueError):
        return None


def scan_runs(root: str | Path, env_labels: Mapping[str, str] | None = None) -> Scan:
    """Every finished run under ``root`` (``summary.json`` found at any depth), and the diverged
    ones in ``Scan.diverged``.

    ``env_labels`` maps an env name as written in a run (gymnasium id or alias) to the label it
    is reported under, so runs that named one env two ways share a column. Raises UsageError
    when ``root`` is not a folder or holds no finished run.
    """
    root = Path(root)
    if not root.is_dir():
        raise UsageError(f"runs folder {str(root)!r} does not exist or is not a folder")
    labels = env_labels or {}
    scan = Scan(root, [])
    for summary_path in sorted(root.rglob("summary.json")):
        folder = summary_path.parent
        try:
            s = _read_json(summary_path)
        except (OSError, ValueError):
            scan.skipped["unreadable summary.json"] += 1
            continue
        if not isinstance(s, dict):
            scan.skipped["unreadable summary.json"] += 1
            continue
        config = preset = eval_every = None
        # "module:EnvId" and "EnvId" (with --import) name one env: one column.
        run_env = str(s.get("env")).rpartition(":")[2]
        env_options: dict = {}
        if (folder / "config.json").is_file():
            try:
                c = _read_json(folder / "config.json")
                config, preset, eval_every = c.get("config"), c.get("preset"), c.get("eval_every")
                run_env = labels.get(c.get("env_id"), run_env)
                env_options = dict(c.get("env_options") or {})
            except (OSError, ValueError, AttributeError, TypeError):
                scan.warnings.append(f"{folder}: config.json unreadable; its config is unknown")
        agent = str(s.get("agent"))
        agent = f"{agent}[{preset}]" if preset else agent
        constraint = expected_cost_constraint(config, folder / "certify.json")
        if constraint is not None:  # judged by another rule: never pooled with chance seeds
            agent = f"{agent} ({constraint.label})"
        run_env = labels.get(run_env, run_env)
        if env_options:  # another setting of the world: a column of its own, never pooled
            options = ", ".join(f"{k}={v}" for k, v in sorted(env_options.items()))
            run_env += f"{OPTIONS_OPEN}{options}]"
        status = s.get("status")
        if status != "finished":
            why = str(status) if status else "without a status"
            scan.skipped[why] += 1
            if "agent" in s and "env" in s:
                scan.excluded.setdefault((agent, run_env), Counter())[why] += 1
            # A diverged run is a result, read on for Table 1 (as `safedrl compare` counts it);
            # an interrupted or pruned one is unfinished work, and compare never pools one.
            if status != "diverged":
                continue
        try:
            conv = s["interactions_to_convergence"]
            threshold = s["reward_threshold"]
            seed, steps_done = int(s["seed"]), int(s["steps_done"])
            budget = int(s.get("steps_budget", steps_done))
            interactions = None if conv is None else int(conv)
            threshold = None if threshold is None else float(threshold)
            _ = s["agent"], s["env"]
        except (KeyError, TypeError, ValueError):
            if status == "finished":
                scan.skipped["summary.json missing fields"] += 1
            else:  # already counted as diverged; only its Table 1 value is unknown
                scan.warnings.append(f"{folder}: diverged run's summary.json misses fields; "
                                     "left out of Table 1")
            continue
        final = s.get("final_eval")
        if status != "finished":  # nothing was certified: Table 2 counts it as uncertified
            scan.diverged.append(Run(
                path=folder, agent=agent, env=run_env, seed=seed, steps_done=steps_done,
                budget=budget, threshold=threshold, interactions=interactions, final_eval=None,
                certify=None, config=config if isinstance(config, Mapping) else None,
                eval_every=eval_every if isinstance(eval_every, int) else None, status=status,
                constraint=constraint))
            continue
        certify = None
        if (folder / "certify.json").is_file():
            try:
                certify = _read_json(folder / "certify.json")
            except (OSError, ValueError):
                certify = None
            if eval_counts(certify) is None:
                scan.warnings.append(f"{folder}: certify.json unreadable or without "
                                     "episodes/violations; its final_eval is used instead")
                certify = None
        scan.runs.append(Run(
            path=folder, agent=agent, env=run_env, seed=seed, steps_done=steps_done, budget=budget,
            threshold=threshold, interactions=interactions,
            final_eval=final if isinstance(final, Mapping) else None, certify=certify,
            config=config if isinstance(config, Mapping) else None,
            eval_every=eval_every if isinstance(eval_every, int) else None,
            constraint=constraint))
    if scan.found == 0:
        raise UsageError(f"no training runs under {str(root)!r} (no summary.json found; "
                         "`safedrl train AGENT ENV --steps N --out DIR` makes one)")
    if not scan.runs:
        raise UsageError(f"no finished runs under {str(root)!r}: {scan.describe()}")
    return scan
