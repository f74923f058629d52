"""Service configuration: ``EVAP_*`` environment variables (pydantic-settings).

Constructed in the app's lifespan (never at import), so each app, and each test, reads the
environment it was started with. Defaults touch loopback only: Zenoh in peer mode listening on
``tcp/127.0.0.1:7447``, multicast scouting off, no outgoing connections.

Access (SPEC 7; docs/deploying.md): ``EVAP_API_KEYS`` (keys file), ``EVAP_ALLOW_ANONYMOUS``,
``EVAP_METRICS_PUBLIC``; on Zenoh ``EVAP_ZENOH_MODE=router`` with ``EVAP_ZENOH_USERS``, TLS
through ``EVAP_ZENOH_CONFIG``. Without a keys file only loopback clients are served.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal, get_args

from pydantic import Field, TypeAdapter, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

# The shipped model, found next to the package (not relative to the working directory).
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "models" / "meta_filter.pt"

BackendName = Literal["meta_filter", "ekf", "ekf_augmented"]


def otel_from_env() -> bool:
    """``EVAP_OTEL`` read alone, as the field parses it: the app is built at import, before
    the other settings are read (in its lifespan)."""
    raw = os.environ.get("EVAP_OTEL")
    return False if raw is None else TypeAdapter(bool).validate_python(raw)


def log_from_env() -> tuple[str, str]:
    """``EVAP_LOG_LEVEL`` and ``EVAP_LOG_FORMAT`` read alone, as the fields parse them: the
    service's log lines are set up when the app is built, before uvicorn's first line."""
    out = []
    for name in ("log_level", "log_format"):
        field, raw = Settings.model_fields[name], os.environ.get(f"EVAP_{name.upper()}")
        if raw is None:
            out.append(field.default)
        elif raw.lower() in get_args(field.annotation):
            out.append(raw.lower())
        else:
            raise ValueError(f"EVAP_{name.upper()}={raw!r}: set it to one of "
                             f"{', '.join(get_args(field.annotation))}")
    return out[0], out[1]


def split_endpoints(value: str) -> list[str]:
    """``"tcp/127.0.0.1:7447, tcp/127.0.0.1:7448"`` -> list of endpoints (empty string: none)."""
    return [e.strip() for e in value.split(",") if e.strip()]


class Settings(BaseSettings):
    """All knobs of the service; each field ``name`` is read from ``EVAP_NAME``."""

    model_config = SettingsConfigDict(env_prefix="EVAP_", extra="ignore")

    model: Path = Field(DEFAULT_MODEL, description="the evaporator's TorchScript meta-filter "
                        "model file")
    plants: str = Field(
        "", description="the plant classes served, comma-separated: built-in names "
        "(evaporator, quadruple_tank) or plant-class files (docs/plants.md); default: every "
        "built-in class")
    models: str = Field(
        "", description="meta-filter models of the other classes: a directory holding "
        "<class>.pt, or comma-separated <class>=<path> pairs (which win over EVAP_MODEL for "
        "the evaporator); default: the shipped models directory. A class without a model "
        "serves the EKF backends only")
    default_plant: str = Field(
        "evaporator", description="plant class of sessions created without one (a name "
        "among EVAP_PLANTS; Zenoh auto-create)")
    default_backend: BackendName = Field(
        "meta_filter", description="backend of sessions created without one (Zenoh auto-create)"
    )
    zenoh: bool = Field(True, description="run the Zenoh bridge (on/off)")
    zenoh_mode: Literal["peer", "client", "router"] = Field(
        "peer", description="peer (default), client (of EVAP_ZENOH_CONNECT's router) or router: "
        "the service is the Zenoh router the plants connect to in client mode (needed for "
        "EVAP_ZENOH_USERS)")
    zenoh_listen: str = Field("tcp/127.0.0.1:7447", description="comma-separated endpoints")
    zenoh_connect: str = Field("", description="comma-separated endpoints (default: none)")
    zenoh_multicast: bool = Field(False, description="multicast scouting (off unless set on)")
    zenoh_config: Path | None = Field(
        None, description="Zenoh JSON5 file for everything else (TLS certificates: "
        "transport/link/tls/listen_certificate, listen_private_key; endpoints such as "
        "tls/0.0.0.0:7447 go in EVAP_ZENOH_LISTEN)")
    zenoh_users: Path | None = Field(
        None, description="Zenoh user/password file (usrpwd dictionary: 'user:password' lines; "
        "user 'T' reaches the sessions 'T.*', user 'T.P' the session 'T.P' only). Set: a "
        "participant without valid credentials cannot connect, and the service installs "
        "Zenoh access control (plants put their sessions' samples and receive their x_hat "
        "and error; only the service publishes x_hat and error). Needs EVAP_ZENOH_MODE=router")
    api_keys: Path | None = Field(
        None, description="access keys file ('tenant role sha256hex' lines, written by "
        "python -m service.keys); re-read on SIGHUP. Set: every request but /healthz and "
        "/readyz needs 'Authorization: Bearer <key>' (or the dashboard's cookie, for reading)")
    allow_anonymous: bool = Field(
        False, description="without EVAP_API_KEYS, serve clients beyond loopback too, without "
        "a key (default: only loopback clients are served without keys)")
    metrics_public: bool = Field(
        False, description="/metrics without a key (a Prometheus scraper without one)")
    max_sessions: int = Field(1024, ge=1, description="open sessions at most")
    idle_timeout_s: float = Field(3600.0, gt=0, description="evict sessions idle this long [s]")
    max_batch_samples: int = Field(1000, ge=1, description="samples in one POST at most")
    max_pending: int = Field(10000, ge=1, description="queued samples per session at most")
    max_body_bytes: int = Field(
        1 << 20, ge=1024, description="a samples body or Zenoh payload at most [bytes] (others: "
        "64 KiB at most); larger ones are refused with 413 while they are read")
    body_timeout_s: float = Field(
        30.0, gt=0, description="a request body must arrive whole within this time [s] (408)")
    microbatch_ms: float = Field(
        2.0, ge=0, description="meta_filter: wait this long [ms] to gather sessions in one call"
    )
    max_microbatch: int = Field(256, ge=1, description="meta_filter: sessions in one call at most")
    threads: int | None = Field(None, ge=1, description="torch intra-op threads (None: torch's)")
    kv_cache: Literal["float32", "bfloat16"] = Field(
        "float32", description="meta_filter: dtype of the KV cache. bfloat16 halves the bytes "
        "a step reads (faster batched steps); estimates then differ from the model's forward "
        "by that rounding, float32 keeps them equal to it (to 1e-5)")
    zenoh_queue: int = Field(65536, ge=1, description="pending Zenoh publications at most")
    # At least max_batch_samples: one POSTed batch of an inline (EKF) session is committed
    # at once, before any reader gets a turn, and a reader that keeps up must lose none of it.
    otel: bool = Field(
        False, description="FastAPI's OpenTelemetry spans, metrics and logs, for a process that "
        "configures an OpenTelemetry provider (read when the app is built); off: the service's "
        "Prometheus /metrics only, and no per-request check for a provider")
    events_queue: int = Field(
        1024, ge=1, description="/sessions/{id}/events: events queued per reader at most")
    max_event_readers: int = Field(256, ge=1, description="open event streams at most")
    state: str = Field(
        "sqlite:///evap-state.sqlite", description="where sessions outlive the process: "
        "sqlite:///PATH (a file, relative to the working directory; sqlite:////abs/path), "
        "redis://HOST:PORT/DB (a Redis server, shared by replicas) or off")
    snapshot_s: float = Field(2.0, gt=0, description="snapshot the changed sessions this often [s]")
    drain_s: float = Field(
        10.0, gt=0, description="SIGTERM: stop intake, apply and publish what is queued, "
        "snapshot and exit within this long [s]")
    replica_id: str | None = Field(
        None, description="run as one replica of several behind a Zenoh router (SPEC 9; "
        "docs/cluster.md): this process's id (letters, digits, '-', '_'; unique among the live "
        "replicas). Set: needs EVAP_ZENOH_MODE=client, EVAP_ZENOH_CONNECT=<router> and a shared "
        "EVAP_STATE=redis://...; unset: one process, every session local")
    foreign_ring: int = Field(
        100_000, ge=1, description="replicas: Zenoh samples of sessions owned elsewhere kept "
        "(the newest) so that a replica taking a session over applies those its previous owner "
        "had not; it should cover EVAP_SNAPSHOT_S plus the lease at the cluster's sample rate")
    handoff_wait_s: float = Field(
        10.0, gt=0, description="replicas: how long a new owner waits for the previous owner "
        "to release a session (its owner token to go) before it takes it anyway")
    state_reset: bool = Field(
        False, description="a state file that cannot be read (damaged, newer schema) is moved "
        "aside (renamed) and the service starts without its sessions; unset, such a file stops "
        "the start")

    log_level: Literal["debug", "info", "warning", "error", "critical"] = Field(
        "info", description="the service's own log lines (the evap.* loggers) at this level "
        "and above, on stderr; a --log-config that configures the root or evap logger decides "
        "instead")
    log_format: Literal["text", "json"] = Field(
        "text", description="text: 'time LEVEL logger: message' lines; json: one object a line "
        "(time, level, logger, message), uvicorn's own default lines too, for log shippers")

    @field_validator("zenoh_mode", "kv_cache", "log_level", "log_format", mode="before")
    @classmethod
    def _lower(cls, v: object) -> object:
        return v.lower() if isinstance(v, str) else v

    @model_validator(mode="after")
    def _users_need_router(self) -> Settings:
        if self.zenoh_users is not None and self.zenoh and self.zenoh_mode != "router":
            raise ValueError("EVAP_ZENOH_USERS needs EVAP_ZENOH_MODE=router: plants connect to "
                             "the service in client mode and its access control applies there")
        return self

    @model_validator(mode="after")
    def _replicas_need_a_router_and_redis(self) -> Settings:
        if self.replica_id is None:
            return self
        wrong = []
        if not self.zenoh:
            wrong.append("EVAP_ZENOH=on (replicas meet over Zenoh)")
        if self.zenoh_mode != "client":
            wrong.append("EVAP_ZENOH_MODE=client (replicas connect to a router: "
                         "python -m service.router --listen tcp/127.0.0.1:7447)")
        if not self.connect_endpoints:
            wrong.append("EVAP_ZENOH_CONNECT=<the router's endpoint>, e.g. tcp/127.0.0.1:7447")
        if not self.state.startswith("redis://"):
            wrong.append("EVAP_STATE=redis://HOST:PORT/DB (a state store the replicas share)")
        if self.zenoh_users is not None:
            wrong.append("no EVAP_ZENOH_USERS (users and access control belong in the router's "
                         "--config)")
        if wrong:
            raise ValueError(f"EVAP_REPLICA_ID={self.replica_id!r} needs " + "; ".join(wrong))
        return self

    @property
    def listen_endpoints(self) -> list[str]:
        return split_endpoints(self.zenoh_listen)

    @property
    def connect_endpoints(self) -> list[str]:
        return split_endpoints(self.zenoh_connect)
