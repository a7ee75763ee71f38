"""``mns`` with a bad ``MNS_*`` setting or data directory: exit 2 with one line naming
the variable and what was wrong, never a traceback (CONTRACT.md, the command line)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize(
    "env,needle",
    [
        ({"MNS_PORT": "abc"}, "MNS_PORT='abc'"),
        ({"MNS_TOKEN_EXPIRE_S": "-1"}, "MNS_TOKEN_EXPIRE_S='-1'"),
        ({"MNS_STATE_RATE_HZ": "5"}, "MNS_STATE_RATE_HZ='5'"),
        ({"MNS_DATA_DIR": ""}, "MNS_DATA_DIR='': Value error, must not be empty"),
        ({"MNS_DATA_DIR": "/proc/mns-nowhere"}, "MNS_DATA_DIR '/proc/mns-nowhere': cannot make it"),
    ],
)
def test_a_bad_setting_exits_2_with_one_line(tmp_path, env, needle) -> None:
    full = {**os.environ, "MNS_DATA_DIR": str(tmp_path / "data"), **env}
    p = subprocess.run(
        [sys.executable, "-m", "app.cli", "user", "add", "zed", "--role", "observer"],
        input="a-long-enough-Passw0rd\n", capture_output=True, text=True, cwd=REPO, env=full,
        timeout=120,
    )  # fmt: skip
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and needle in lines[0], p.stderr
    assert not (REPO / "mns.db").exists()
