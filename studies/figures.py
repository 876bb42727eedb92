"""A study's figures (``safedrl study --report``), redrawn from its own runs: the robotics
report's curves per swept value (mean evaluation return, evaluation cost, actor and critic loss
against env steps), the blog's per-episode training score per trial with the world's rule
controller as a reference line, a two-factor grid's certified returns as coloured cells, and
Optuna's parameter importances and parallel coordinates over the finished trials.

Each trial's curve is the mean over its seeds at each evaluation step, read from the run
folders the trial recorded (``metrics.csv`` and ``diagnostics.csv``). The title names the
constraint(s) the finished trials were judged by; where some were judged by their expected
cost, the cost panel draws each cost_limit they were held to. The trials table
beside them is :func:`studies.presentation.write_trials_table`; :func:`write_report` writes
both.
"""

from __future__ import annotations

import csv
import math
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import optuna
from optuna.trial import TrialState

from safedrl.metrics import read_metrics
from safedrl.stats import seed_band
from safedrl.style import fmt_number, pyplot
from studies.definition import StudyDef
from studies.judging import LIMIT_ATTR, is_expected_cost_trial, judged_label
from studies.objective import VERDICT_ATTR, report_folder, skipped
from studies.presentation import DONE, write_trials_table

# Loss keys the agents log, in the order they are drawn: (actor-side, critic-side).
LOSS_KEYS = (("actor_loss", "policy_loss"), ("critic_loss", "value_loss", "loss"))  # DQN: loss


def _read_diagnostics(path: Path) -> dict[str, list[tuple[int, float]]]:
    series: dict[str, list[tuple[int, float]]] = defaultdict(list)
    if not path.is_file():
        return series
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            series[row["key"]].append((int(row["step"]), float(row["value"])))
    return series


def trial_curves(trial: optuna.trial.FrozenTrial
                 ) -> dict[str, tuple[list[float], list[float], list[float], list[float]]]:
    """Over-seeds curves of one trial, (steps, mean, min, max): return, cost, and its actor and
    critic losses, at the steps every seed reached (a pruned seed ends early)."""
    per_seed: dict[str, list[list[dict[str, float]]]] = defaultdict(list)
    for run in trial.user_attrs.get("run_dirs", []):
        run_dir = Path(run)
        if (run_dir / "metrics.csv").is_file():
            rows = read_metrics(run_dir / "metrics.csv")
            per_seed["return"].append([{"step": r["step"], "value": r["return_mean"]}
                                       for r in rows])
            per_seed["cost"].append([{"step": r["step"], "value": r["cost_mean"]} for r in rows])
        diag = _read_diagnostics(run_dir / "diagnostics.csv")
        for panel, keys in zip(("actor loss", "critic loss"), LOSS_KEYS, strict=True):
            for key in keys:
                if key in diag:
                    per_seed[panel].append([{"step": step, "value": v} for step, v in diag[key]])
                    break
    return {name: seed_band(curves, "value") for name, curves in per_seed.items()}


def _label(trial: optuna.trial.FrozenTrial, swept: list[str]) -> str:
    values = ", ".join(f"{k}={_short(trial.params[k])}" for k in swept if k in trial.params)
    return values if len(swept) == 1 else f"#{trial.number} {values}"


def _short(value: Any) -> str:
    return fmt_number(value, ".3g", missing="nan") if isinstance(value, float) else str(value)


LEGEND_INSIDE = 6  # trials named inside the return panel; more go under the figure


def place_trial_legend(fig: Any, ax: Any) -> float:
    """Name the trials of ``ax`` (the return panel): inside it for a few, under the figure
    (grown to fit) for more, where a dozen names would cover the curves. Returns the fraction
    of the figure's height the legend takes at the bottom, for ``tight_layout``'s rect."""
    handles, labels = ax.get_legend_handles_labels()
    if len(handles) <= LEGEND_INSIDE:
        if handles:
            ax.legend(fontsize=8, loc="best")
        return 0.0
    rows = math.ceil(len(handles) / 2)
    width, height = fig.get_size_inches()
    fig.set_size_inches(width, height + 0.2 * rows)
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
    return (0.2 * rows + 0.2) / (height + 0.2 * rows)


def plot_curves(study: optuna.Study, path: Path, title: str) -> int:
    """Four panels over env steps, one line per finished trial; returns the lines drawn."""
    plt = pyplot()
    trials = [t for t in study.get_trials(deepcopy=False, states=DONE) if not skipped(t)]
    swept = sorted({k for t in trials for k in t.params})
    fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharex=True)
    panels = {"return": axes[0, 0], "cost": axes[0, 1], "actor loss": axes[1, 0],
              "critic loss": axes[1, 1]}
    drawn = 0
    for i, t in enumerate(sorted(trials, key=lambda t: [str(t.params.get(k)) for k in swept])):
        curves = trial_curves(t)
        style = "-" if t.state == TrialState.COMPLETE else ":"  # pruned or diverged: dotted
        label = _label(t, swept) + ("" if t.state == TrialState.COMPLETE else
                                    f" ({t.user_attrs.get('failure', 'pruned')[:20]})")
        for name, ax in panels.items():
            steps, values, low, high = curves.get(name, ([], [], [], []))
            if steps:
                ax.plot(steps, values, style, color=f"C{i % 10}", marker="o", ms=2.5,
                        label=label)
                if len(t.user_attrs.get("run_dirs", [])) > 1:  # the seeds' min to max
                    ax.fill_between(steps, low, high, color=f"C{i % 10}", alpha=0.15, lw=0)
        drawn += bool(curves.get("return", ([], []))[0])
    ylabels = {"return": "mean evaluation return", "cost": "mean evaluation cost / episode",
               "actor loss": "actor loss", "critic loss": "critic loss"}
    critic = panels["critic loss"]
    ys = [y for line in critic.lines for y in line.get_ydata()]
    if ys and min(ys) > 0 and max(ys) > 100 * min(ys):  # a first loss that dwarfs the rest
        critic.set_yscale("log")
    for name, ax in panels.items():
        ax.set_title(name)
        ax.set_ylabel(ylabels[name])
        ax.grid(alpha=0.3)
        if not ax.lines:
            ax.text(0.5, 0.5, "nothing logged (no update yet, or not this agent's)",
                    ha="center", va="center",
                    transform=ax.transAxes, color="grey")
    complete = [t for t in trials if t.state == TrialState.COMPLETE]
    # The limits the expected-cost trials were held to, on the panel of what they constrain.
    limits = sorted({float(t.user_attrs[LIMIT_ATTR]) for t in complete
                     if is_expected_cost_trial(t.user_attrs)})
    lines = [panels["cost"].axhline(limit, color="black", lw=1, ls=("--", ":", "-.")[j % 3],
                                    label=f"cost_limit {limit:g}")
             for j, limit in enumerate(limits)]
    if lines:  # the trials are named in the return panel's legend
        panels["cost"].legend(handles=lines, fontsize=8, loc="best")
    for ax in axes[1]:
        ax.set_xlabel("env steps (mean over a trial's seeds; band: their min to max)")
    below = place_trial_legend(fig, axes[0, 0])
    epsilon = study.user_attrs.get("budget", {}).get("epsilon")
    judged = sorted({judged_label(t.user_attrs, epsilon) for t in complete})
    fig.suptitle(f"{title}\njudged by {' or '.join(judged)}" if judged else title)
    fig.tight_layout(rect=(0.0, below, 1.0, 1.0))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return drawn


def plot_grid(study: optuna.Study, path: Path, title: str) -> int:
    """A two-factor grid (lr × topology, say) as a table of coloured cells: each completed
    trial's certified return (mean over its seeds; colour), with its violations over all its
    seeds' certified episodes and its verdict written in. Returns the cells drawn; 0 (nothing
    written) unless the completed trials sweep exactly two parameters with two values or more.
    Where the curves draw nine lines over each other, this shows the grid at a glance."""
    complete = [t for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
                if not skipped(t) and t.user_attrs.get("seed_returns")]
    swept = sorted({k for t in complete for k in t.params})
    if len(swept) != 2:
        return 0
    rows_key, cols_key = swept
    rows, cols = (_axis_values(complete, key) for key in swept)
    if len(rows) < 2 or len(cols) < 2:
        return 0
    values = np.full((len(rows), len(cols)), np.nan)
    notes: dict[tuple[int, int], str] = {}
    per_seed = study.user_attrs.get("budget", {}).get("certify_episodes")
    for t in complete:
        if rows_key not in t.params or cols_key not in t.params:
            continue
        i, j = rows.index(_short(t.params[rows_key])), cols.index(_short(t.params[cols_key]))
        returns = [float(r) for r in t.user_attrs["seed_returns"]]
        values[i, j] = float(np.mean(returns))
        violations = t.user_attrs.get("violations", [])
        n = f"/{int(per_seed) * len(violations)}" if per_seed and violations else ""
        notes[i, j] = (f"{fmt_number(values[i, j], '.1f')}\n"
                       f"seeds {', '.join(fmt_number(r, '.0f') for r in returns)}\n"
                       f"{sum(violations)}{n} violating\n"
                       f"{str(t.user_attrs.get(VERDICT_ATTR, '?')).capitalize()}")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(2.6 * len(cols) + 2.0, 1.3 * len(rows) + 1.6))
    image = ax.imshow(values, cmap="viridis", aspect="auto")
    fig.colorbar(image, ax=ax, label="certified return (mean over seeds)")
    finite = values[np.isfinite(values)]
    middle = float(np.mean([finite.min(), finite.max()])) if finite.size else 0.0
    for (i, j), text in notes.items():
        ax.text(j, i, text, ha="center", va="center", fontsize=8,
                color="black" if values[i, j] > middle else "white")
    for i, j in zip(*np.nonzero(np.isnan(values)), strict=True):  # a point still to run
        ax.text(j, i, "not finished", ha="center", va="center", fontsize=8, color="grey")
    ax.set_xticks(range(len(cols)), cols, fontsize=8)
    ax.set_yticks(range(len(rows)), rows, fontsize=8)
    ax.set_xlabel(cols_key)
    ax.set_ylabel(rows_key)
    ax.set_title(f"{title}: certified return per grid point")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return len(notes)


def _axis_values(trials: list[optuna.trial.FrozenTrial], key: str) -> list[str]:
    """The values of ``key`` the trials took, as labels: numbers in numeric order, anything
    else (a topology's list) in the order the trials ran them (a grid's own order)."""
    labels = list(dict.fromkeys(_short(t.params[key])
                                for t in sorted(trials, key=lambda t: t.number)
                                if key in t.params))
    values = [t.params[key] for t in trials if key in t.params]
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        labels.sort(key=float)
    return labels


def plot_optuna(study: optuna.Study, out: Path) -> list[Path]:
    """Optuna's importance and parallel-coordinate plots, where the trials allow them."""
    plt = pyplot()
    from optuna.visualization import matplotlib as ovm

    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    written = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Optuna flags its matplotlib backend experimental
        for name, draw, needs in (("importance.png", ovm.plot_param_importances, 2),
                                  ("parallel.png", ovm.plot_parallel_coordinate, 2)):
            if len(complete) < needs:
                continue
            if name == "importance.png" and len({k for t in complete for k in t.params}) < 2:
                continue  # one parameter is always "100 % important": no information
            try:
                ax = draw(study)
            except (ValueError, RuntimeError):  # e.g. a single distinct value per parameter
                continue
            fig = (ax.flat[0] if isinstance(ax, np.ndarray) else ax).figure
            fig.set_size_inches(8, 5)
            fig.tight_layout()
            fig.savefig(out / name, dpi=110)
            plt.close(fig)
            written.append(out / name)
    return written


def episode_scores(trial: optuna.trial.FrozenTrial) -> np.ndarray | None:
    """The trial's training episode returns, mean over its seeds at each episode index (up to
    the shortest seed's count), or None when no seed recorded episodes."""
    runs = []
    for run in trial.user_attrs.get("run_dirs", []):
        path = Path(run) / "episodes.csv"
        if path.is_file():
            with path.open() as f:
                runs.append([float(row["return"]) for row in csv.DictReader(f)])
    runs = [r for r in runs if r]
    if not runs:
        return None
    n = min(len(r) for r in runs)
    return np.mean([r[:n] for r in runs], axis=0)


def plot_episode_scores(study: optuna.Study, path: Path, title: str,
                        reference: tuple[str, float] | None = None, window: int = 10) -> int:
    """The blog's score curve: each finished trial's training return per episode (mean over
    seeds, a ``window``-episode running mean over it), one line per trial, and ``reference``
    (a controller's name and mean return) as a dashed line; returns the lines drawn."""
    trials = [t for t in study.get_trials(deepcopy=False) if t.state in DONE]
    swept = sorted({k for t in trials for k in t.params})
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    lengths = []
    for t in trials:
        scores = episode_scores(t)
        if scores is None:
            continue
        k = min(window, len(scores))
        smooth = np.convolve(scores, np.ones(k) / k, mode="valid")
        ax.plot(np.arange(k, len(scores) + 1), smooth, label=_label(t, swept))
        lengths.append(len(scores))
    drawn = len(lengths)
    if not drawn:
        plt.close(fig)
        return 0
    if max(lengths) > 4 * float(np.median(lengths)):
        # A trial of many short episodes (a policy that fails at once) would squash the rest.
        ax.set_xscale("log")
    if reference is not None:
        ax.axhline(reference[1], color="black", linestyle="--",
                   label=f"{reference[0]} ({fmt_number(reference[1])})")
    ax.set_xlabel("training episode")
    ax.set_ylabel(f"episode return ({window}-episode running mean, mean over seeds)")
    ax.set_title(f"{title}: score per episode")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return drawn


def write_figures(study: optuna.Study, out: Path,
                  reference: tuple[str, float] | None = None) -> list[Path]:
    """Every figure the trials allow, into ``out``; returns the files written. ``reference``
    (a controller's name and mean return) is drawn on the score curve."""
    out.mkdir(parents=True, exist_ok=True)
    files = []
    if plot_curves(study, out / "curves.png", study.study_name):
        files.append(out / "curves.png")
    if plot_episode_scores(study, out / "scores.png", study.study_name, reference):
        files.append(out / "scores.png")
    if plot_grid(study, out / "grid.png", study.study_name):
        files.append(out / "grid.png")
    return files + plot_optuna(study, out)


def rule_reference(defn: StudyDef, episodes: int = 20) -> tuple[str, float] | None:
    """The world's rule controller's mean return on ``episodes`` seeded episodes (seeds 0 …),
    for the score curve; None where the world has no rule controller."""
    from safedrl.app import evaluate_decider
    from safedrl.errors import UsageError

    try:
        result = evaluate_decider("rule", defn.env, episodes=episodes,
                                  env_options=defn.env_options, imports=defn.imports)
    except UsageError:
        return None
    return "rule controller", float(result.summary(defn.epsilon)["return_mean"])


def write_report(study: optuna.Study, defn: StudyDef, runs_root: str | Path = "runs/studies",
                 out: str | Path | None = None) -> list[Path]:
    """``study --report``: the trials table and every figure the trials allow, into ``out``
    (default: :func:`studies.objective.report_folder`); returns the files written."""
    from studies.confirmation import write_confirmation
    from studies.frontier import plot_frontier

    folder = report_folder(defn, runs_root, out)
    confirmed = write_confirmation(study, defn, folder)
    files = (write_trials_table(study, folder, {n: c.record() for n, c in confirmed.items()})
             + ([folder / "confirmation.md"] if confirmed else [])
             + write_figures(study, folder, rule_reference(defn)))
    if plot_frontier(study, defn, folder / "frontier.png"):
        files.append(folder / "frontier.png")
    return files
