"""Server settings from the environment (``MNS_*``), via pydantic-settings.

No secret lives in code: the JWT signing key comes from ``MNS_SECRET_KEY`` or, when that
is unset, from ``$MNS_DATA_DIR/secret_key``, generated on first use with mode 0600 and
read once per process (a new key file takes effect at the next start).

``MNS_DATA_DIR`` defaults to ``$XDG_DATA_HOME/mns`` (``~/.local/share/mns``): users,
audit, saved vectors and recordings (``mns.db``, ``recordings/``), the last recorded pose
(``last_pose.json``) and the key.
"""

from __future__ import annotations

import ipaddress
import os
import re
import secrets
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from servo.sources import ConfigError


def default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "mns"


#: the data dir's signing key, read once per process (Settings.signing_key)
_FILE_KEYS: dict[Path, str] = {}

_LABEL = re.compile(r"^(?!-)[A-Za-z0-9_-]{1,63}(?<!-)$")  # "_": /etc/hosts, containers


def check_host(host: str) -> str:
    """``host`` (stripped; an IPv6 address without its brackets) if it is an IP address
    or a well-formed host name, else ValueError naming why.

    A dotted string of numbers that is not an IPv4 address (``256.1.1.1``) is refused here
    rather than looked up as a name.
    """
    h = host.strip()
    bracketed = h.startswith("[") and h.endswith("]")
    bare = h[1:-1] if bracketed else h
    try:
        ip = ipaddress.ip_address(bare)
    except ValueError:
        ip = None
    if ip is not None and (not bracketed or ip.version == 6):
        return bare
    labels = h.rstrip(".").split(".")
    if all(lab.isdigit() for lab in labels) or ":" in h or "[" in h or "]" in h:
        raise ValueError(f"not an IP address: {host!r}")
    if not h or len(h) > 253 or not all(_LABEL.match(lab) for lab in labels):
        raise ValueError(f"not an IP address nor a host name: {host!r}")
    return h


def is_loopback(host: str) -> bool:
    """True for localhost and the loopback addresses (an IPv4-mapped one included)."""
    if host.rstrip(".").lower() == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    mapped = getattr(ip, "ipv4_mapped", None)
    return ip.is_loopback or (mapped is not None and mapped.is_loopback)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="MNS_", extra="ignore", frozen=True)

    data_dir: Path = Field(default_factory=default_data_dir, description="where data lives")
    secret_key: SecretStr | None = Field(default=None, description="JWT signing key; default: file")
    config: Path | None = Field(default=None, description="suite TOML; default configs/suite.toml")
    host: str = Field(default="127.0.0.1", description="address to bind: an IP or a host name")
    port: int = Field(default=8000, ge=1, le=65535, description="TCP port")
    token_expire_s: float = Field(default=900.0, gt=0, description="bearer token lifetime, s")
    session_expire_s: float = Field(default=8 * 3600.0, gt=0, description="browser session, s")
    recording_reserve_bytes: int = Field(
        default=1 << 30,
        ge=0,
        description="disk space a session recording leaves free for the audit trail, bytes "
        "(assumed: 1 GiB)",
    )
    login_max_s: float = Field(
        default=12 * 3600.0,
        gt=0,
        description="a refresh does not carry a login past this age since its password, s "
        "(assumed: a long shift)",
    )
    stop_grace_s: float = Field(
        default=600.0, ge=0, description="POST /stop accepts tokens expired this long ago, s"
    )
    allowed_origins: list[str] = Field(
        default_factory=list, description="extra Origins allowed besides the server's own"
    )
    forwarded_allow_ips: list[str] = Field(
        default_factory=list,
        description="proxies whose X-Forwarded-For is believed (the client address of a "
        "login's lockout, the access log); none by default: the socket's peer is the client",
    )
    allowed_hosts: list[str] = Field(
        default_factory=list,
        description="Host names answered besides loopback's and the bound address "
        '(DNS rebinding, app/hosts.py); ["*"]: any',
    )
    cookie_secure: bool = Field(default=False, description="mark cookies Secure (behind TLS)")
    twin: str = Field(default="twin.live:LiveTwin", description="module:Class the worker drives")
    plant: str = Field(
        default="embedded",
        pattern=r"^(embedded|boundary|[A-Za-z_][\w.]*:[A-Za-z_]\w*)$",
        description="the plant the live servo drives (servo.plant): embedded (the twin, "
        "servo and plant fused), boundary (the twin's plant through the Plant boundary, "
        "tick by tick, as a real drive's adapter is driven), or module:factory "
        "(factory(simulator) -> servo.plant.Plant)",
    )
    state_rate_hz: float = Field(default=50.0, ge=30.0, le=200.0, description="telemetry rate, Hz")
    persist_period_s: float = Field(
        default=0.5, gt=0, description="last-pose persistence period, s"
    )
    worker_start_timeout_s: float = Field(
        default=180.0, gt=0, description="numba may compile first"
    )
    worker_hang_timeout_s: float = Field(
        default=2.0,
        gt=0,
        description="a worker silent this long (it sends its state at 50 Hz) is killed and "
        "restarted, latched in a fault with no motion, s",
    )
    lag_fault_s: float | None = Field(
        default=None,
        gt=0,
        description="override of the config's safety.lag_fault_s, s (a loaded test machine)",
    )
    jog_max_age_s: float | None = Field(
        default=None,
        gt=0,
        description="override of the config's safety.jog_max_age_s, s (a loaded test machine)",
    )
    job_timeout_s: float = Field(default=1800.0, gt=0, description="experiment/identify job cap, s")
    viser_port: int = Field(
        default=8090, ge=0, le=65535, description="loopback port of the 3D scene (proxied)"
    )
    scene: bool = Field(default=True, description="serve the 3D scene (viser) behind /viser/")
    scene_isolated: bool = Field(
        default=True,
        description="embed the scene from an origin of its own (a second port), so that "
        "its work never holds the console page's thread (off: from the console's origin, "
        "e.g. behind a one-port TLS proxy)",
    )
    scene_port: int = Field(
        default=0,
        ge=0,
        le=65535,
        description="port of the scene's own origin, on the console's host (0: a free "
        "port, told to the page)",
    )

    @property
    def db_path(self) -> Path:
        return self.data_dir / "mns.db"

    @property
    def recordings_dir(self) -> Path:
        return self.data_dir / "recordings"

    @property
    def pose_path(self) -> Path:
        return self.data_dir / "last_pose.json"

    def config_path(self) -> Path:
        if self.config is not None:
            return self.config
        from twin.config import DEFAULT_SUITE

        return DEFAULT_SUITE

    @field_validator("host")
    @classmethod
    def _host_is_an_address(cls, v: str) -> str:
        return check_host(v)

    @property
    def loopback_only(self) -> bool:
        """True when the console binds to this machine's loopback only (the default)."""
        return is_loopback(self.host)

    @field_validator("data_dir", mode="before")
    @classmethod
    def _data_dir_given(cls, v: object) -> object:
        if isinstance(v, str) and not v.strip():
            raise ValueError("must not be empty (it would mean the current directory)")
        return v

    def ensure_data_dir(self) -> Path:
        """Make the data directory (0700); raises ConfigError naming it if it cannot be.

        One that exists with access for others, and is ours, is made 0700: it holds the
        password hashes and the audit trail, which SQLite writes with the umask's modes
        (security review 2026-12-21: mkdir's mode is not applied to a directory that
        exists)."""
        try:
            self.data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
            self.recordings_dir.mkdir(exist_ok=True, mode=0o700)
            st = self.data_dir.stat()
            if st.st_mode & 0o077 and st.st_uid == os.getuid():
                self.data_dir.chmod(0o700)
        except OSError as exc:
            raise ConfigError(
                f"MNS_DATA_DIR {str(self.data_dir)!r}: cannot make it ({exc.strerror})"
            ) from exc
        return self.data_dir

    def signing_key(self) -> str:
        """The JWT key: ``MNS_SECRET_KEY`` or the data dir's ``secret_key`` (created 0600)."""
        if self.secret_key is not None:
            return self.secret_key.get_secret_value()
        path = self.data_dir / "secret_key"
        key = _FILE_KEYS.get(path)
        if key is not None:  # every request checks a token: no file read each time
            return key
        self.ensure_data_dir()
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            pass
        else:
            with os.fdopen(fd, "w") as f:
                f.write(secrets.token_hex(32))
        key = path.read_text().strip()
        if key:
            _FILE_KEYS[path] = key
        return key
