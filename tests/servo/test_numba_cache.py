"""servo.numba_cache: an edit in a file a cached kernel inlines reaches the machine code.

Numba's cache keys on the defining file only, so without the guard the second run below
prints the old value (observed with numba 0.68)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

MAIN = """from numba import njit
from pkgx import dep
from pkgx.dep import f
from servo.numba_cache import invalidate_on_change

@njit(cache=True)
def g():
    return f()

invalidate_on_change(__name__, [dep.__file__])
print(g())
"""


def _dep(value: int) -> str:
    head = "from numba import njit\n\n\n@njit(cache=True, inline='always')\n"
    return head + f"def f():\n    return {value}\n"


def test_an_edit_in_an_inlined_dependency_is_compiled(tmp_path):
    pkg = tmp_path / "pkgx"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "main.py").write_text(MAIN)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "cache"),
           "PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO)])}  # fmt: skip

    def run() -> str:
        p = subprocess.run([sys.executable, "-c", "import pkgx.main"], env=env,
                           capture_output=True, text=True, timeout=120, check=False)  # fmt: skip
        assert p.returncode == 0, p.stderr
        return p.stdout.strip()

    (pkg / "dep.py").write_text(_dep(1))
    assert run() == "1"
    assert run() == "1"  # from the cache
    (pkg / "dep.py").write_text(_dep(2))
    assert run() == "2"
    assert list((tmp_path / "cache").rglob("main.deps.sha256"))
