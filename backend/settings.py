"""Server settings, from (highest first) explicit values (command-line flags), ``REHAB_*`` environment
variables, a TOML or JSON config file (``--config`` or ``REHAB_CONFIG``), and the defaults below.

These are pydantic-settings' own sources in that order (:meth:`Settings.settings_customise_sources`).
An invalid setting stops start-up with one line naming it the way it was given: the flag, the environment
variable or the config file's key (:func:`load_settings`). An unknown ``REHAB_*`` variable (a typo) is
logged as a warning with the closest setting's name. ``rehab config sample`` prints a commented config
file generated from this class (:func:`sample_config`).
"""

from __future__ import annotations

import contextvars
import difflib
import ipaddress
import json
import logging
import os
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import (
    BaseSettings,
    JsonConfigSettingsSource,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
    TomlConfigSettingsSource,
)

log = logging.getLogger("rehab.settings")
_UDP = re.compile(r"^udp://(?P<host>[A-Za-z0-9.\-\[\]:]+):(?P<port>\d{1,5})$")
ENV_PREFIX = "REHAB_"
_PASSWORD = re.compile(r"(://[^:/@]*:)[^@]*@")
#: ``REHAB_*`` variables that are not settings: the config file's path, and the test suite's and the
#: benchmarks' own switches
OTHER_VARIABLES = frozenset(
    {"REHAB_CONFIG", "REHAB_TEST_POSTGRES_URL", "REHAB_CHROMIUM", "REHAB_NO_JIT", "REHAB_ARTIFACTS",
     "REHAB_WEB_BENCH"}
)  # fmt: skip
_CONFIG_FILE: contextvars.ContextVar[Path | None] = contextvars.ContextVar("rehab_config_file", default=None)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="forbid", frozen=True)

    control_rate_hz: int = Field(1000, ge=100, le=2000, description="Control loop rate [Hz]")
    arm: str = Field("sim", description="'sim' (simulated arm) or 'udp://HOST:PORT' (networked device)")
    host: str = Field("127.0.0.1", description="HTTP bind address (loopback by default)")
    port: int = Field(8000, ge=1, le=65535, description="HTTP port")
    viser_port: int = Field(8080, ge=0, le=65535, description="viser 3D view port (0: disabled)")
    stop_port: int = Field(
        0,
        ge=-1,
        le=65535,
        description="e-stop listener port, outside the event loop (0: any free port, reported in "
        "GET /api/engine; -1: off)",
    )
    data_dir: Path = Field(Path("data"), description="Directory for the SQLite database and exports")
    database_url: str | None = Field(None, description="SQLAlchemy URL; default: SQLite file in data_dir")
    demo: bool = Field(False, description="Demo mode (seeded data, simulated arm)")
    heartbeat_timeout_s: float = Field(2.0, ge=0.2, le=30.0, description="Dashboard heartbeat bound (WDG-4)")
    outage_budget_ms: float = Field(
        20.0,
        ge=2.0,
        le=45.0,
        description="Cap on the loop-outage budget [ms] (WDG-1): a run's budget is the largest outage its "
        "arm and limits keep within 1 deg (docs/safety.md), at most this",
    )
    sensor_freshness_periods: int = Field(
        3, ge=1, le=50, description="k: no fresh sample for k*T trips (WDG-3)"
    )
    inactivity_logout_min: float = Field(
        15.0, ge=1.0, le=240.0, description="Automatic log-off after inactivity"
    )
    station: str = Field(
        "station-1", pattern=r"^[A-Za-z0-9_.\-]{1,32}$", description="This server's station name"
    )
    realtime_priority: bool = Field(True, description="Try SCHED_FIFO for the loop (falls back cleanly)")
    loop_keep_awake: Literal["auto", "on", "off"] = Field(
        "auto",
        description="Keep the loop's CPU from halting (a SCHED_IDLE spinner); auto: on a virtual machine",
    )
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = Field(
        "INFO", description="Level of the rehab.* and server log lines"
    )
    log_format: Literal["text", "json"] = Field(
        "text",
        description="text: one readable line per record; json: one JSON object per line (a log shipper)",
    )
    metrics: bool = Field(
        True, description="Serve Prometheus metrics at GET /metrics (loop, trips, API, telemetry)"
    )
    auto_upgrade: bool = Field(
        True,
        description="Apply pending database migrations at start-up (a SQLite database is backed up first)",
    )
    backup_dir: Path | None = Field(
        None,
        description="Where `rehab db backup` and the start-up upgrade put backups; default data_dir/backups",
    )

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        """Flags (init) > environment > config file > defaults; no .env or secrets directory."""
        path = _CONFIG_FILE.get()
        if path is None:
            return init_settings, env_settings
        if path.suffix.lower() == ".json":
            return init_settings, env_settings, JsonConfigSettingsSource(settings_cls, json_file=path)
        return init_settings, env_settings, TomlConfigSettingsSource(settings_cls, toml_file=path)

    # ---- the clinical API under abuse: proxies, log-ins, request bodies, bookings (docs/api.md) ----
    trusted_proxies: tuple[str, ...] = Field(
        (),
        description="Addresses or networks (CIDR) of reverse proxies whose X-Forwarded-For is believed; "
        "none by default (the client address is the TCP peer's)",
    )
    login_hash_concurrency: int = Field(
        1, ge=1, le=8, description="Password hashes computed at once (each Argon2id: 64 MiB, ~1 s)"
    )
    max_body_bytes: int = Field(
        1_048_576, ge=4096, le=67_108_864, description="Largest request body accepted (413 above)"
    )
    early_start_min: float = Field(
        15.0, ge=0.0, le=1440.0, description="A booked session may start at most this early [min]"
    )

    @field_validator("trusted_proxies")
    @classmethod
    def _proxies(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for item in v:
            try:
                ipaddress.ip_network(item, strict=False)
            except ValueError:
                raise ValueError(f"{item!r} is not an IP address or network") from None
        return v

    @field_validator("arm")
    @classmethod
    def _arm_spec(cls, v: str) -> str:
        m = _UDP.match(v)
        if v == "sim":
            return v
        if m is None:
            raise ValueError("must be 'sim' or 'udp://HOST:PORT'")
        if not 1 <= int(m["port"]) <= 65535:
            raise ValueError(f"the device's UDP port {int(m['port'])} is outside [1, 65535]")
        return v

    @field_validator("database_url")
    @classmethod
    def _database_url(cls, v: str | None) -> str | None:
        if v is None:
            return v
        scheme = v.split("://", 1)[0] if "://" in v else ""
        if scheme.split("+", 1)[0] not in ("sqlite", "postgresql", "postgres"):
            raise ValueError(
                f"unsupported database {scheme or v!r}: use sqlite:///PATH or postgresql://USER@HOST/DB"
            )
        from sqlalchemy.engine import make_url
        from sqlalchemy.exc import ArgumentError

        try:
            _ = make_url(v).port
        except (ValueError, ArgumentError) as exc:
            raise ValueError(f"malformed database URL ({exc})") from None
        return v

    def sqlalchemy_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'rehab.sqlite3').resolve()}"

    def backups(self) -> Path:
        return self.backup_dir or self.data_dir / "backups"


def _read_config(path: Path) -> dict[str, Any]:
    """The config file's keys (checked here so that its errors name the file, not a traceback)."""
    if not path.exists():
        raise ValueError(f"config file {path} does not exist")
    if not path.is_file():
        raise ValueError(f"config file {path} is not a file")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"config file {path} cannot be read: {exc}") from None
    try:
        data = json.loads(text) if path.suffix.lower() == ".json" else tomllib.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"config file {path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config file {path}: not TOML ({exc})") from None
    if not isinstance(data, dict):
        raise ValueError(f"config file {path}: expected a table of settings at the top level")
    return data


def _closest(name: str, names: list[str]) -> str:
    match = difflib.get_close_matches(name, names, n=1, cutoff=0.6)
    return f" (did you mean {match[0]!r}?)" if match else ""


def unknown_variables(environ: Mapping[str, str]) -> list[str]:
    """One warning per ``REHAB_*`` variable that is no setting, naming the closest setting's variable."""
    known = {ENV_PREFIX + name.upper() for name in Settings.model_fields}
    out = []
    for key in sorted(environ):
        upper = key.upper()
        if upper.startswith(ENV_PREFIX) and upper not in known and upper not in OTHER_VARIABLES:
            match = difflib.get_close_matches(upper, sorted(known), n=1, cutoff=0.6)
            hint = f" (did you mean {match[0]}?)" if match else ""
            out.append(f"unknown environment variable {key} is ignored{hint}")
    return out


def load_settings(config_file: Path | str | None = None, **overrides: Any) -> Settings:
    """Settings from ``overrides`` (CLI flags; None means not given), the environment, ``config_file``
    (default: ``REHAB_CONFIG``) and the defaults, in that order.

    Raises ``ValueError`` with one line naming the offending setting as it was given.
    """
    if config_file is None and os.environ.get("REHAB_CONFIG"):
        config_file = os.environ["REHAB_CONFIG"]
    path = Path(config_file) if config_file is not None else None
    file_data = _read_config(path) if path is not None else {}
    for line in unknown_variables(os.environ):
        log.warning("%s", line)
    given = {k: v for k, v in overrides.items() if v is not None}
    token = _CONFIG_FILE.set(path)
    try:
        return Settings(**given)
    except ValidationError as exc:
        raise ValueError(_describe(exc, given, file_data, path)) from None
    finally:
        _CONFIG_FILE.reset(token)


def _describe(
    exc: ValidationError, given: dict[str, Any], file_data: dict[str, Any], path: Path | None
) -> str:
    err = exc.errors()[0]
    field = str(err["loc"][0]) if err["loc"] else ""
    names = sorted(Settings.model_fields)
    if err["type"] == "extra_forbidden":
        if field in file_data:
            return f"config file {path}: unknown key {field!r}{_closest(field, names)}"
        return f"unknown setting {field!r}{_closest(field, names)}"
    msg = str(err["msg"]).removeprefix("Value error, ")

    def shown(value: Any) -> str:  # a database URL's password is never echoed
        return repr(_PASSWORD.sub(r"\1***@", value) if isinstance(value, str) else value)

    if field in given:
        return f"invalid setting {field} (given as an option, {shown(given[field])}): {msg}"
    env = {k.upper(): v for k, v in os.environ.items()}
    var = ENV_PREFIX + field.upper()
    if var in env:
        return f"invalid setting {var}={shown(env[var])}: {msg}"
    if field in file_data:
        return f"config file {path}: invalid key {field!r} = {shown(file_data[field])}: {msg}"
    return f"invalid setting {field or 'settings'}: {msg}"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, list | tuple):  # a TOML array
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    return json.dumps(str(value))


def sample_config() -> str:
    """A TOML config file with every setting commented out at its default, each with its description and
    its environment variable (``rehab config sample``)."""
    lines = [
        "# rehab-pam settings (TOML). Give the file with `rehab serve --config FILE` or REHAB_CONFIG=FILE.",
        "# Precedence, highest first: command-line flags, REHAB_* environment variables, this file, defaults.",
        "# Every key below is commented out at its default value; uncomment what you change.",
        "",
    ]
    for name, info in Settings.model_fields.items():
        lines.append(f"# {info.description or name}")
        lines.append(f"# (environment: {ENV_PREFIX}{name.upper()})")
        default = info.get_default(call_default_factory=True)
        if default is None:
            lines.append(f"# {name} =   (no default)")
        else:
            lines.append(f"# {name} = {_toml_value(default)}")
        lines.append("")
    return "\n".join(lines)
