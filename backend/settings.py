"""Server settings: environment variables with the ``REHAB_`` prefix, an optional TOML/JSON config file.

An invalid setting stops start-up with one line naming it (see :func:`load_settings`).
"""

from __future__ import annotations

import ipaddress
import json
import re
import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

_UDP = re.compile(r"^udp://(?P<host>[A-Za-z0-9.\-\[\]:]+):(?P<port>\d{1,5})$")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="REHAB_", extra="forbid", frozen=True)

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
    missed_deadline_limit: int = Field(
        3, ge=1, le=20, description="Consecutive missed deadlines before a trip (WDG-1)"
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
    api_estop_watch: bool = Field(
        True,
        description="See the API port's e-stops on the socket, from a compiled thread, before the event loop",
    )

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
        15.0, ge=0.0, le=240.0, description="A booked session may start at most this early [min]"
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
        if v == "sim" or _UDP.match(v):
            return v
        raise ValueError("must be 'sim' or 'udp://HOST:PORT'")

    def sqlalchemy_url(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'rehab.sqlite3').resolve()}"


def load_settings(config_file: Path | None = None, **overrides: Any) -> Settings:
    """Build settings from the environment, an optional config file and explicit overrides (CLI flags).

    Raises ``ValueError`` with one line naming the offending setting.
    """
    values: dict[str, Any] = {}
    if config_file is not None:
        text = Path(config_file).read_text()
        values.update(json.loads(text) if str(config_file).endswith(".json") else tomllib.loads(text))
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return Settings(**values)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "settings"
        raise ValueError(f"invalid setting REHAB_{field.upper()}: {err['msg']}") from None
