"""Shared fixtures: the two configuration files of the house and their loaded models.

One fixture config and one suite config serve every test (issue #2): tests read them
from here and never override a parameter to reach a number.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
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


@pytest.fixture(autouse=True, scope="session")
def cheap_password_hashes() -> Iterator[tuple[object, str]]:
    """Passwords hashed at a test's cost in this process: argon2id still, at 1 MiB and
    one pass (2 ms) instead of the product's 64 MiB, three passes (0.2 s here).  The
    in-process servers seed six users and log them in up front, 2.4 s of argon2 a test
    at the product's cost, and a login's hash held the harness's heartbeat threads up
    on a loaded day.  Servers in a child process verify with the product's hasher (a
    cheap stored hash is rehashed there at its first login, as in production after a
    cost change).  ``real_password_hashes`` restores the product's for a test.
    Yields the product's (hasher, dummy hash)."""
    from pwdlib import PasswordHash  # noqa: PLC0415
    from pwdlib.hashers.argon2 import Argon2Hasher  # noqa: PLC0415

    from app import auth  # noqa: PLC0415

    product = (auth._hasher, auth._DUMMY_HASH)
    cheap = PasswordHash((Argon2Hasher(time_cost=1, memory_cost=1024, parallelism=1),))
    auth._hasher, auth._DUMMY_HASH = cheap, cheap.hash("a dummy for unknown names")
    yield product
    auth._hasher, auth._DUMMY_HASH = product


@pytest.fixture
def real_password_hashes(
    cheap_password_hashes: tuple[object, str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The product's password hasher (argon2id at pwdlib's recommended cost) for a test."""
    from app import auth  # noqa: PLC0415

    monkeypatch.setattr(auth, "_hasher", cheap_password_hashes[0])
    monkeypatch.setattr(auth, "_DUMMY_HASH", cheap_password_hashes[1])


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
