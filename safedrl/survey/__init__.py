"""The survey's two tables, regenerated from this toolkit's own training runs, measured numbers
only (``safedrl report``): Table 1, interactions to convergence, and Table 2, the safety
verdict, per agent × env over seeds.

- :mod:`~safedrl.survey.runs`: reading run folders (:class:`Run`, :class:`Scan`,
  :func:`scan_runs`).
- :mod:`~safedrl.survey.cells`: the cells over seeds and the report that holds them
  (:func:`convergence_cell`, :func:`safety_cell`, :func:`build_report`), and the statistical
  choices; the estimators themselves are :mod:`safedrl.stats`'.
- :mod:`~safedrl.survey.tables`: the cells' wording, the markdown tables and notes, the CSV
  files.
- :mod:`~safedrl.survey.figures`: the two figures.

Colours and number formats are :mod:`safedrl.style`'s, shared with ``safedrl compare``.
"""

from __future__ import annotations

from pathlib import Path

from safedrl.style import NOT_RUN
from safedrl.survey.cells import (
    DEFAULT_RESAMPLES,
    ConvergenceCell,
    SafetyCell,
    SurveyReport,
    build_report,
    convergence_cell,
    safety_cell,
)
from safedrl.survey.figures import plot_interactions, plot_safety
from safedrl.survey.runs import Run, Scan, scan_runs, world_of
from safedrl.survey.tables import (
    AVERAGE,
    TABLE1_FIELDS,
    TABLE2_FIELDS,
    convergence_text,
    notes_markdown,
    safety_text,
    table1_markdown,
    table1_rows,
    table2_markdown,
    table2_rows,
    write_csv,
)

__all__ = [
    "AVERAGE", "DEFAULT_RESAMPLES", "NOT_RUN", "TABLE1_FIELDS", "TABLE2_FIELDS",
    "ConvergenceCell", "Run", "SafetyCell", "Scan", "SurveyReport", "build_report",
    "convergence_cell", "convergence_text", "notes_markdown", "plot_interactions", "plot_safety",
    "safety_cell", "safety_text", "scan_runs", "table1_markdown", "table1_rows",
    "table2_markdown", "table2_rows", "world_of", "write_csv", "write_report",
]


def write_report(report: SurveyReport, out: str | Path) -> list[Path]:
    """table1.md/.csv, table2.md/.csv, interactions.png and safety.png in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    notes = "\n" + notes_markdown(report)
    paths = [out / n for n in ("table1.md", "table1.csv", "table2.md", "table2.csv",
                               "interactions.png", "safety.png")]
    paths[0].write_text(table1_markdown(report) + notes)
    write_csv(TABLE1_FIELDS, table1_rows(report), paths[1])
    paths[2].write_text(table2_markdown(report) + notes)
    write_csv(TABLE2_FIELDS, table2_rows(report), paths[3])
    plot_interactions(report, paths[4])
    plot_safety(report, paths[5])
    return paths
