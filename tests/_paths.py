"""Paths the tests share: the repository root and the real scans beside it.

Importable by test modules (``from _paths import REPO_ROOT``); test modules must not import
``conftest``, because several conftest files exist and the module name is ambiguous.
"""

import os
import pathlib

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
REAL_DATA = pathlib.Path(os.environ.get("GEOADAPT_REAL_DATA", REPO_ROOT.parent / "shared" / "data" / "real"))
