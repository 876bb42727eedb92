"""The study registry: name → study definition file (``studies/*.toml``), and what a script
needs to run one::

    from studies import STUDIES, load_study, run_study
    study = run_study(load_study(STUDIES["tau-sweep"]), "sqlite:///studies.db")

The functions are imported on first use: ``safedrl list`` reads the registry without Optuna.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from studies.definition import find_study, load_study, study_name
    from studies.presentation import best_safe_trial, trial_rows
    from studies.runner import run_study
    from studies.storage import DEFAULT_STORAGE, artifact_dir, open_storage

STUDY_DIR = Path(__file__).parent

# name → definition file; a study is one TOML file in this folder.
STUDIES: dict[str, Path] = {p.stem: p for p in sorted(STUDY_DIR.glob("*.toml"))}

_EXPORTS = {
    "find_study": "studies.definition", "load_study": "studies.definition",
    "study_name": "studies.definition",
    "run_study": "studies.runner",
    "best_safe_trial": "studies.presentation", "trial_rows": "studies.presentation",
    "DEFAULT_STORAGE": "studies.storage", "artifact_dir": "studies.storage",
    "open_storage": "studies.storage",
}

__all__ = ["DEFAULT_STORAGE", "STUDIES", "STUDY_DIR", "artifact_dir", "best_safe_trial",
           "find_study", "load_study", "open_storage", "run_study", "study_name", "trial_rows"]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'studies' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
