"""Where pysurvive is for the libsurvive tests: UVTA_PYSURVIVE_DIR, else <venv>/pysurvive.

Either is a `pip install --target` folder made by the README's cp310-wheel route (CI makes
<venv>/pysurvive); an importable pysurvive (CPython <= 3.10) is used as it is.
"""

from __future__ import annotations

import functools
import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest


@functools.cache
def _locate() -> tuple[str | None, str]:
    """(folder to put on sys.path, "" when importable as is; or None) and why not."""
    env = os.environ.get("UVTA_PYSURVIVE_DIR")
    folder = Path(env) if env else Path(sys.prefix) / "pysurvive"
    if not (folder / "pysurvive" / "__init__.py").is_file():
        if importlib.util.find_spec("pysurvive") is not None:
            return "", ""
        how = "UVTA_PYSURVIVE_DIR" if env else f"no {folder}; set UVTA_PYSURVIVE_DIR"
        return None, f"pysurvive not installed ({how}; README 'VIVE trackers: pysurvive')"
    probe = f"import sys; sys.path.insert(0, {str(folder)!r}); import pysurvive"
    run = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    if run.returncode != 0:
        last = (run.stderr.strip().splitlines() or [f"exit code {run.returncode}"])[-1]
        return None, f"pysurvive in {folder} does not load here: {last}"
    return str(folder), ""


@pytest.fixture
def pysurvive_dir() -> str:
    """The folder holding pysurvive ("" when it is importable); skips where it cannot load."""
    folder, why = _locate()
    if folder is None:
        pytest.skip(why)
    return folder
