"""The comparison's figures: return with its interval beside the violation bound per decider
(and, where a row is judged by its expected cost, the mean episode cost against its limit),
and the learning curves over training seeds."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from safedrl.comparison.tables import fmt_return
from safedrl.safety import DEFAULT_EPSILON
from safedrl.style import NO_VERDICT_COLOUR, pyplot, verdict_colour


def plot_comparison(summaries: Sequence[Mapping[str, Any]], path: str | Path,
                    title: str = "") -> None:
    """Return with its 95 % interval per decider (left; one dot per training seed) next to the
    bound on P(violation) with the ε line (the bar's colour is the verdict). Where some row is
    judged by the expected-cost constraint, a third panel draws every row's mean episode cost
    with its interval; a judged row's in its verdict's colour, with its cost bound and its
    cost_limit, and its violation bar grey: that bar is shown, not judged."""
    plt = pyplot()
    from matplotlib.patches import Patch

    names = [s["decider"] for s in summaries]
    scale = max((abs(s["return_mean"]) for s in summaries), default=0.0)
    labels = [f"{s['decider']}\n{s['seeds']}×{s['episodes']} ep." if s.get("train_seeds")
              and s["seeds"] > 1 else f"{s['decider']}\n{s['episodes']} ep."
              for s in summaries]
    rotation = 20 if len(names) > 4 else 0
    x = list(range(len(names)))
    expected = [s.get("constraint") == "expected_cost" for s in summaries]
    panels = 3 if any(expected) else 2
    width = max(4.5, 1.1 + 1.0 * len(names))  # per panel
    fig, axes = plt.subplots(1, panels, figsize=(width * panels, 4.2))
    ax_r, ax_b = axes[0], axes[1]
    for i, s in enumerate(summaries):
        mean, lo, hi = s["return_mean"], s["return_ci_low"], s["return_ci_high"]
        colour = "C0" if s.get("kind") == "agent" else "C1"
        if not (math.isnan(lo) or math.isnan(hi)):
            ax_r.errorbar([i], [mean], yerr=[[mean - lo], [hi - mean]], fmt="o", ms=7,
                          capsize=6, color=colour, lw=1.5)
        else:
            ax_r.plot([i], [mean], "o", ms=7, color=colour)
        per_seed = [p["return_mean"] for p in s.get("per_seed") or []]
        if len(per_seed) > 1:
            ax_r.plot([i + 0.15] * len(per_seed), per_seed, ".", color="grey", ms=5)
        ax_r.annotate(fmt_return(mean, scale), (i, mean), xytext=(-9, 0), textcoords="offset points",
                      ha="right", va="center", fontsize=8)  # the seeds' dots are on the right
    ax_r.set_xticks(x, labels, rotation=rotation)
    means = [abs(s["return_mean"]) for s in summaries if abs(s["return_mean"]) > 0]
    if means and max(means) > 100 * min(means):
        # A diverged agent next to good controllers: on a linear axis the controllers'
        # intervals would shrink to a dot. Linear near zero, logarithmic beyond.
        ax_r.set_yscale("symlog", linthresh=min(means))
        ax_r.set_ylabel("return per episode (symlog scale)")
        values = [v for s in summaries for v in (s["return_mean"], s["return_ci_low"],
                                                 s["return_ci_high"]) if not math.isnan(v)]
        values += [p["return_mean"] for s in summaries for p in s.get("per_seed") or []]
        # Symlog autoscaling pads by decades; pad by 8 % of the drawn span instead.
        tr = ax_r.yaxis.get_transform()
        lo, hi = tr.transform([min(values), max(values)])
        pad = 0.08 * (hi - lo or 1.0)
        ax_r.set_ylim(*tr.inverted().transform([lo - pad, hi + pad]))
    else:
        ax_r.set_ylabel("return per episode")
    ax_r.set_title("return, 95 % CI (grey: each seed's mean)", fontsize=10)
    ax_r.grid(alpha=0.3, axis="y")
    ax_r.set_xlim(-0.6, len(names) - 0.4)
    ax_r.legend(handles=[Patch(color="C1", label="controller"), Patch(color="C0",
                                                                      label="agent")],
                loc="best", fontsize=8)

    bounds = [s["violation_bound"] for s in summaries]
    # A row judged by its expected cost has no chance verdict to colour its bar with.
    colours = [NO_VERDICT_COLOUR if e else verdict_colour(s["verdict"])
               for s, e in zip(summaries, expected, strict=True)]
    ax_b.bar(x, bounds, color=colours, width=0.6)
    for i, s in enumerate(summaries):  # the label says it all: no legend to hide a bar
        judged = "judged by E[cost]" if expected[i] else s["verdict"]
        ax_b.annotate(f"{s['violations']}/{s['episodes_total']}\n{judged}",
                      (i, bounds[i]), xytext=(0, 3), textcoords="offset points", ha="center",
                      va="bottom", fontsize=8)
    eps = summaries[0]["epsilon"] if summaries else 0.05
    ax_b.axhline(eps, color="black", ls="--", lw=1)
    ax_b.annotate(f"ε = {eps:g}", (1.0, eps), xycoords=("axes fraction", "data"),
                  xytext=(-3, 3), textcoords="offset points", ha="right", fontsize=8)
    ax_b.set_xticks(x, labels, rotation=rotation)
    ax_b.set_xlim(-0.6, len(names) - 0.4)
    ax_b.set_ylim(0, 1.2)
    ax_b.set_yticks([0, 0.2, 0.4, 0.6, 0.8, 1.0])
    ax_b.set_ylabel("P(violation) ≤  (one-sided 95 % Clopper–Pearson)", fontsize=9)
    ax_b.set_title("violation bound; label: violations k/n, verdict", fontsize=10)
    ax_b.grid(alpha=0.3, axis="y")
    if panels == 3:
        _plot_costs(axes[2], summaries, expected, labels, rotation)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_costs(ax: Any, summaries: Sequence[Mapping[str, Any]], expected: Sequence[bool],
                labels: Sequence[str], rotation: int) -> None:
    """The mean episode cost per decider with its interval: a row judged by its expected cost
    in its verdict's colour, with its cost bound (▼) and its cost_limit (a dashed bar across
    its slot, since each agent has its own); the others grey, shown but not judged."""
    drawn = [0.0]  # every value drawn, for the axis's top
    for i, (s, judged) in enumerate(zip(summaries, expected, strict=True)):
        mean = s["cost_mean"]
        lo, hi = s.get("cost_ci_low"), s.get("cost_ci_high")
        colour = verdict_colour(s["verdict"]) if judged else "grey"
        if lo is not None and hi is not None and not (math.isnan(lo) or math.isnan(hi)):
            ax.errorbar([i], [mean], yerr=[[mean - lo], [hi - mean]], fmt="o", ms=7, capsize=6,
                        color=colour, lw=1.5)
        else:
            ax.plot([i], [mean], "o", ms=7, color=colour)
        drawn += [v for v in (mean, hi) if v is not None and math.isfinite(v)]
        if not judged:
            continue
        bound, limit = s.get("cost_bound"), s["cost_limit"]
        drawn.append(limit)
        if bound is not None and not math.isnan(bound):
            ax.plot([i + 0.18], [bound], "v", ms=7, color=colour)
            drawn.append(bound)
        ax.plot([i - 0.32, i + 0.32], [limit, limit], color="black", ls="--", lw=1.2)
        ax.annotate(f"{s['verdict']} at ≤ {limit:g}", (i, limit), xytext=(0, 3),
                    textcoords="offset points", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(labels)), labels, rotation=rotation)
    ax.set_xlim(-0.6, len(labels) - 0.4)
    ax.set_ylim(0, 1.15 * max(drawn) or 1.0)  # room above for the limits' labels
    ax.set_ylabel("episode cost (steps in the danger set)", fontsize=9)
    ax.set_title("mean cost, 95 % CI; ▼ cost bound, -- cost_limit", fontsize=10)
    ax.grid(alpha=0.3, axis="y")


def plot_seed_curves(bands: Mapping[str, Mapping[str, Sequence[Sequence[float]]]],
                     path: str | Path, title: str = "", threshold: float | None = None,
                     levels: Mapping[str, float] | None = None,
                     bound_levels: Mapping[str, float] | None = None,
                     epsilon: float = DEFAULT_EPSILON, subtitle: str | None = None) -> None:
    """Learning curves over training seeds: for each agent, ``bands[name][key]`` is
    (steps, mean, min, max) of ``key`` ("return_mean", "violation_bound") over its seeds,
    drawn as the mean with a min–max band; controllers are horizontal lines at their level.
    A single run's ``learning_curve.png`` is the same figure with one seed (``subtitle=""``:
    no legend of bands to explain)."""
    plt = pyplot()

    fig, (ax_r, ax_c) = plt.subplots(2, 1, figsize=(9.5, 6.5), sharex=True,
                                     gridspec_kw={"height_ratios": [3, 2]})
    for i, (name, band) in enumerate(bands.items()):
        for ax, key in ((ax_r, "return_mean"), (ax_c, "violation_bound")):
            steps, mean, lo, hi = band[key]
            # The bound's line is the worst seed's, as in the table: a mean of bounds is none.
            line = hi if key == "violation_bound" else mean
            ax.plot(steps, line, marker="o", ms=3, color=f"C{i}", label=name)
            if any(a != b for a, b in zip(lo, hi, strict=True)):
                ax.fill_between(steps, lo, hi, color=f"C{i}", alpha=0.2, lw=0)
    styles = ["--", ":", "-."]
    for i, (name, level) in enumerate((levels or {}).items()):
        ax_r.axhline(level, ls=styles[i % 3], color=f"C{len(bands) + i}", label=name)
    for i, (name, level) in enumerate((bound_levels or {}).items()):
        ax_c.axhline(level, ls=styles[i % 3], color=f"C{len(bands) + i}", label=name)
    if threshold is not None:
        ax_r.axhline(threshold, color="grey", lw=0.8, label=f"threshold {threshold:g}")
    ax_r.set_ylabel("evaluation return")
    if subtitle is None:
        subtitle = ("agents: mean over training seeds, band min–max (training evaluations); "
                    "controllers: level on the compared episodes")
    if subtitle:
        ax_r.set_title(subtitle, fontsize=9)
    # Outside the axes: inside, a legend hides whichever curve sits in its corner.
    ax_r.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax_r.grid(alpha=0.3)
    ax_c.axhline(epsilon, color="black", lw=0.8, ls="--")
    ax_c.annotate(f"ε = {epsilon:g}", (1.0, epsilon), xycoords=("axes fraction", "data"),
                  xytext=(-3, 3), textcoords="offset points", ha="right", fontsize=8)
    ax_c.set_ylabel("P(violation) bound" + ("\n(line: worst seed)" if subtitle else ""))
    ax_c.set_xlabel("env steps")
    ax_c.set_ylim(0, 1.05)
    ax_c.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
