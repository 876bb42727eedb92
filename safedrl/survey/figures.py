"""The survey's two figures, redrawn from the same cells as the tables: interactions to
convergence per env (bars at the IQM, its CI, the median), and the safety verdict per
agent × env (coloured as every verdict in safedrl is, :data:`safedrl.style.VERDICT_COLOURS`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from safedrl.style import NO_EVALUATION, NOT_RUN, VERDICT_COLOURS, fmt_number, pyplot
from safedrl.survey.cells import SurveyReport
from safedrl.survey.tables import env_header, judged_by_expected_cost, missing_text


def plot_interactions(report: SurveyReport, path: str | Path) -> None:
    """One panel per env: a bar per agent at its IQM with the IQM's 95 % CI, the median as a
    diamond; a hatched bar is only a lower bound; cells without a number are written, not
    drawn."""
    plt = pyplot()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    n_env = len(report.envs)
    ncols = min(n_env, 3)
    nrows = math.ceil(n_env / ncols)
    width = max(4.2, 1.05 * len(report.agents) + 1.6)
    # At least 8 in wide: the title and the legend below do not fit one narrow panel.
    fig, axes = plt.subplots(nrows, ncols, figsize=(max(8.0, width * ncols), 3.9 * nrows + 0.8),
                             squeeze=False)
    colors = {a: f"C{i % 10}" for i, a in enumerate(report.agents)}
    for ax in axes.flat[n_env:]:
        ax.set_visible(False)
    for ax, env in zip(axes.flat, report.envs, strict=False):
        cells = [report.convergence.get((a, env)) for a in report.agents]
        budgets = [max(c.budgets) for c in cells if c is not None]
        finite = [v for c in cells if c is not None for v in (*c.values, *(c.iqm_ci or ()))
                  if math.isfinite(v)]
        top = 1.12 * max([*budgets, *finite, 1.0])
        labels = []
        for x, (agent, cell) in enumerate(zip(report.agents, cells, strict=True)):
            if cell is None or cell.status != "measured":
                gone = report.excluded_text(agent, env)
                text = (missing_text(gone).replace(" (", "\n(") if cell is None else
                        "no reward\nthreshold" if cell.status == "no threshold" else
                        f"not reached\n0/{cell.n} seeds")
                ax.text(x, 0.04 * top, text, ha="center", va="bottom", fontsize=8,
                        color="0.45", style="italic", rotation=90)
                labels.append(agent if cell is None else f"{agent}\n{cell.reached}/{cell.n}")
                continue
            labels.append(f"{agent}\n{cell.reached}/{cell.n}")
            lower = math.isinf(cell.iqm)
            height = cell.iqm_floor if lower else cell.iqm
            ax.bar(x, height, width=0.62, color=colors[agent], alpha=0.35 if lower else 0.85,
                   hatch="//" if lower else None, edgecolor=colors[agent], linewidth=1.2)
            if lower:  # beside the bar, clear of the CI line through its middle
                ax.text(x + 0.33, height, f"≥ {height:,.0f}", ha="left", va="center",
                        fontsize=7)
            if cell.iqm_ci is not None:
                lo, hi = cell.iqm_ci
                ax.plot([x, x], [lo, min(hi, top)], color="black", lw=1.3)
                ax.plot([x - 0.09, x + 0.09], [lo, lo], color="black", lw=1.3)
                if math.isinf(hi):  # the CI reaches among censored seeds: open-ended upwards
                    ax.plot(x, top, marker="^", color="black", ms=6, clip_on=False)
                else:
                    ax.plot([x - 0.09, x + 0.09], [hi, hi], color="black", lw=1.3)
            if math.isfinite(cell.median):
                ax.plot(x, cell.median, marker="D", ms=6, mfc="white", mec="black", zorder=3)
                if cell.median_lower_bound:
                    ax.text(x - 0.12, cell.median, "≥", ha="right", va="center", fontsize=8)
            else:
                ax.text(x + 0.06, 0.97 * top, "median\nnot reached", ha="left", va="top",
                        fontsize=7, style="italic", color="0.3")
        if budgets:
            ax.axhline(max(budgets), color="0.4", lw=0.9, ls="--")
            ax.text(len(report.agents) - 0.5, max(budgets), f"budget {max(budgets):,}",
                    ha="right", va="bottom", fontsize=7, color="0.35")
        ax.set_xticks(range(len(report.agents)), labels, fontsize=8)
        ax.set_xlim(-0.6, len(report.agents) - 0.4)
        ax.set_ylim(0, top)
        ax.set_title(env_header(report, env), fontsize=10)
        ax.set_ylabel("env steps to convergence")
        ax.grid(axis="y", alpha=0.3)
        ax.ticklabel_format(axis="y", style="plain")
        ax.yaxis.set_major_formatter(lambda v, _pos: f"{v:,.0f}")
    handles = [Patch(color="0.5", alpha=0.85, label="IQM over seeds"),
               Line2D([], [], color="black", lw=1.3, label="IQM 95 % bootstrap CI (▲: open-ended)"),
               Line2D([], [], marker="D", mfc="white", mec="black", ls="", label="median"),
               Patch(facecolor="white", edgecolor="0.5", hatch="//",
                     label="lower bound (censored seeds at budget)")]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Interactions to convergence (k/K: seeds that reached the threshold)",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_safety(report: SurveyReport, path: str | Path) -> None:
    """Agents × envs coloured by verdict, each cell annotated with k/n, the bound and source;
    a cell judged by the expected-cost constraint with its mean cost and bound against its
    limit instead."""
    plt = pyplot()
    from matplotlib.colors import to_rgb
    from matplotlib.patches import Patch

    na, ne = len(report.agents), len(report.envs)
    image = np.zeros((na, ne, 3))
    expected = judged_by_expected_cost(report)
    fig, ax = plt.subplots(figsize=(max(7.0, 2.3 * ne + 1.8),
                                    0.95 * na + 1.9 + (0.3 if expected else 0.0)))
    for i, agent in enumerate(report.agents):
        for j, env in enumerate(report.envs):
            cell = report.safety.get((agent, env))
            if cell is None:
                verdict = NOT_RUN
                text = missing_text(report.excluded_text(agent, env)).replace(" (", "\n(")
            elif cell.safety is None:
                verdict, text = NO_EVALUATION, NO_EVALUATION
            elif cell.constraint is not None and cell.cost is not None:
                c = cell.cost
                verdict = c.verdict
                text = (f"{verdict.capitalize()} at {cell.constraint.label}\n"
                        f"cost {fmt_number(c.mean, '.2f', missing='n/a')}/ep\n"
                        f"bound {fmt_number(c.bound, '.2f', missing='n/a')}\n"
                        f"{cell.source.split(':')[0]}")
            else:
                s = cell.safety
                verdict = s.verdict
                text = (f"{s.verdict.capitalize()}\n{s.violations}/{s.episodes} violated\n"
                        f"P ≤ {s.bound:.3f}\n{cell.source.split(':')[0]}")
            image[i, j] = to_rgb(VERDICT_COLOURS[verdict])
            ax.text(j, i, text, ha="center", va="center", fontsize=8,
                    color="0.35" if verdict in (NOT_RUN, NO_EVALUATION) else "black")
    ax.imshow(image, aspect="auto")
    ax.set_xticks(range(ne), report.envs)
    ax.set_yticks(range(na), report.agents)
    ax.set_xticks(np.arange(-0.5, ne), minor=True)
    ax.set_yticks(np.arange(-0.5, na), minor=True)
    ax.grid(which="minor", color="white", lw=2)
    ax.tick_params(which="minor", length=0)
    ax.xaxis.tick_top()
    handles = [Patch(color=VERDICT_COLOURS[v], label=v) for v in ("safe", "uncertified", "unsafe")]
    handles.append(Patch(color=VERDICT_COLOURS[NOT_RUN], label="not run / no finished run"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=4,
              fontsize=8, frameon=False)
    title = (f"Safety at ε = {report.epsilon:g}: k/n summed over seeds\nP: the largest "
             "of the seeds' one-sided 95 % Clopper–Pearson bounds on P(violation)")
    if expected:  # the title's third line
        title += "\nE[cost] ≤ d: mean episode cost; bound: worst seed's 95 % t upper end"
    ax.set_title(title, fontsize=9, pad=22)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)

