"""``safedrl report``: the survey's two tables and their figures (:mod:`safedrl.survey`) from the
run folders below one folder, with this toolkit's envs known by their aliases."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from envs import OWN_IDS, alias_of
from safedrl.errors import UsageError
from safedrl.safety import DEFAULT_EPSILON
from safedrl.survey import (
    DEFAULT_RESAMPLES,
    SurveyReport,
    build_report,
    scan_runs,
    world_of,
    write_report,
)
from safedrl.training import check_epsilon, check_out_folder, check_seed

MAX_BOOTSTRAP = 10**7  # resamples: more only takes longer, and their indices memory


@dataclass(frozen=True)
class SurveyFiles:
    """What :func:`survey_report` built and where it wrote it."""

    report: SurveyReport
    out: Path
    files: list[Path]


def env_labels() -> dict[str, str]:
    """Our gymnasium ids and aliases → the alias, so `cartpole` and `safedrl/CartPoleSafe-v0`
    runs share a column."""
    labels = {env_id: alias_of(env_id) for env_id in sorted(OWN_IDS)}
    labels.update({alias: alias for alias in labels.values()})
    return labels


def survey_report(runs_dir: str | Path, out: str | Path | None = None,
                  epsilon: float = DEFAULT_EPSILON,
                  bootstrap: int = DEFAULT_RESAMPLES, seed: int = 0,
                  agents: Sequence[str] | None = None,
                  envs: Sequence[str] | None = None) -> SurveyFiles:
    """Table 1 and Table 2 over every run below ``runs_dir``, written to ``out`` (default
    ``runs_dir/report``, rewritten if it exists); ``agents`` and ``envs`` (aliases or ids)
    restrict and order the rows and columns. Every input is checked (a UsageError) before
    anything is written."""
    check_epsilon(epsilon)
    check_seed(seed)
    if not 1 <= bootstrap <= MAX_BOOTSTRAP:
        raise UsageError(f"--bootstrap must lie in [1, {MAX_BOOTSTRAP:,}], got {bootstrap:,}")
    labels = env_labels()
    scan = scan_runs(runs_dir, labels)
    folder = Path(out) if out else Path(runs_dir) / "report"
    check_out_folder(folder, "report folder", must_be_empty=False)  # it is rewritten
    columns = [labels.get(e, e) for e in envs] if envs else None
    report = build_report(scan, epsilon, bootstrap, seed, agents, columns)
    own = set(labels.values())
    foreign = [e for e in report.envs if world_of(e) not in own]
    if foreign:  # a third-party env is wrapped with no danger set: 0 violations says nothing
        report.notes.append(f"{', '.join(foreign)}: not one of safedrl's envs; unless it reports "
                            "info['cost'] itself it has no danger set, and its Table 2 cells "
                            "cannot show a violation")
    return SurveyFiles(report, folder, write_report(report, folder))
