"""PyBullet, imported without the build-time banner its C extension writes to stderr.

The CLI promises one line on stderr for a bad input; PyBullet's import would add a line of its
own ("pybullet build time: …") to every command that touches a PyBullet world. The banner is
written at import by C code, so Python's ``sys.stderr`` cannot catch it: file descriptor 2 is
pointed at /dev/null for the import only.
"""

from __future__ import annotations

import os
import sys
from types import ModuleType


def _import_quietly() -> ModuleType:
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 2)
        import pybullet
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    return pybullet


p = _import_quietly()
