"""Shared fixtures: the two configuration files of the house and their loaded models.

One fixture config and one suite config serve every test (issue #2): tests read them
from here and never override a parameter to reach a number.
"""

from __future__ import annotations

import gc
from pathlib import Path

import pytest

from servo.config import FixtureConfig, load_fixture
from twin.config import SuiteConfig, load_suite

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    """Collect before each test and freeze what survives: the harness plays the operator
    (heartbeat threads, in-process servers), and a full collection of this process's
    heap (up to 300 ms measured, idle) held its heartbeats past the 500 ms lease timeout
    on a loaded day; the supervisor then rightly stopped the motion and freed the lease.
    Only what a test itself creates is left for the collector during the test."""
    gc.collect()
    gc.freeze()


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the directory holding ``pyproject.toml``)."""
    return REPO


@pytest.fixture(scope="session")
def fixture_path() -> Path:
    """``configs/fixture.toml``: the paper's test fixture of Sec. V."""
    return CONFIGS / "fixture.toml"


@pytest.fixture(scope="session")
def suite_path() -> Path:
    """``configs/suite.toml``: the two-manipulator navigation suite."""
    return CONFIGS / "suite.toml"


@pytest.fixture(scope="session")
def fixture_cfg(fixture_path: Path) -> FixtureConfig:
    """The fixture configuration, loaded once per session (models are frozen)."""
    return load_fixture(fixture_path)


@pytest.fixture(scope="session")
def suite_cfg(suite_path: Path) -> SuiteConfig:
    """The suite configuration, loaded once per session (models are frozen)."""
    return load_suite(suite_path)
