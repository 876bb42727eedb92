"""How results look, wherever they are drawn or written: one colour per verdict, one number
formatter.

``safedrl compare`` (:mod:`safedrl.comparison`) and ``safedrl report`` (:mod:`safedrl.survey`)
both draw verdicts; a reader who meets "safe" in one figure should meet the same colour in the
other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real
from typing import Any

NOT_RUN = "not run"  # a table cell without a single run
NO_EVALUATION = "no evaluation"  # runs, but none with an evaluation to judge them on

# Matplotlib's tableau colours, so a verdict's colour matches the figures' default cycle; one
# light grey for every cell with no verdict, light enough for grey text on it to stay readable.
NO_VERDICT_COLOUR = "#d0d0d0"
VERDICT_COLOURS: dict[str, str] = {
    "safe": "tab:green",
    "unsafe": "tab:red",
    "uncertified": "tab:orange",
    NOT_RUN: NO_VERDICT_COLOUR,
    NO_EVALUATION: NO_VERDICT_COLOUR,
}


def verdict_colour(verdict: str) -> str:
    """The colour of ``verdict``; the no-verdict grey for one this map does not know."""
    return VERDICT_COLOURS.get(verdict, NO_VERDICT_COLOUR)


def fmt_number(x: float | None, spec: str = "g", missing: str = "",
               infinity: str | None = None) -> str:
    """``x`` in the format ``spec``; ``missing`` for None and NaN (a number never measured),
    ``infinity`` in place of "inf" when given (±inf otherwise keep Python's "inf"/"-inf").

    The CSV files want "" and "inf" (the defaults), the terminal tables "n/a", the markdown
    tables "∞": the callers say which.
    """
    if x is None or (isinstance(x, Real) and math.isnan(x)):
        return missing
    if infinity is not None and isinstance(x, Real) and math.isinf(x):
        return infinity if x > 0 else f"-{infinity}"
    return format(x, spec)


def terminal() -> Any:
    """A rich console on stdout; files and pipes get whole tables, unwrapped."""
    from rich.console import Console

    console = Console()
    return console if console.is_terminal else Console(width=160)


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A markdown table; a "|" inside a cell is escaped so it cannot split the cell."""
    esc = [[c.replace("|", "\\|") for c in row] for row in [header, *rows]]
    lines = ["| " + " | ".join(esc[0]) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in esc[1:]]
    return "\n".join(lines) + "\n"


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend: every figure here is written to a file, and a
    machine without a display must draw them too. Imported when first drawn, not at import."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
