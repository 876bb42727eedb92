"""The study registry: name → study definition file (``studies/*.toml``)."""

from __future__ import annotations

from pathlib import Path

STUDY_DIR = Path(__file__).parent

# name → definition file; a study is one TOML file in this folder.
STUDIES: dict[str, Path] = {p.stem: p for p in sorted(STUDY_DIR.glob("*.toml"))}
