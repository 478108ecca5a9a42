"""Typed settings of one service process, read from ``KOOPLINE_*`` env vars and CLI flags.

Build one :class:`ServiceSettings` at start-up and pass it in; nothing reads the environment
elsewhere.  Flags given to ``koopline serve`` override the environment.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Literal

from koopline.model_store.settings import RegistrySettings, comma_list, default_tools_dir
from koopline.service.state import DEFAULT_MAX_OBJECTS, DEFAULT_MAX_PRODUCTS, redact_url
from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import NoDecode, SettingsConfigDict

__all__ = ["PLACEHOLDER_SECRETS", "ServiceSettings"]

log = logging.getLogger("koopline.service")

#: values that are obviously not secrets; refused as tokens
PLACEHOLDER_SECRETS = frozenset({
    "changeme", "change-me", "change_me", "changethis", "secret", "password", "token",
    "admin", "test", "default", "example", "placeholder", "xxx", "none", "null",
})
MIN_TOKEN_LENGTH = 16


def _check_token(name: str, value: str) -> None:
    low = value.strip().lower()
    if low in PLACEHOLDER_SECRETS or any(low.startswith(p) for p in ("changeme", "change-me")):
        raise ValueError(f"{name}: {value[:2]}… is a placeholder, not a secret; set a real token")
    if len(value) < MIN_TOKEN_LENGTH:
        raise ValueError(f"{name}: tokens must be at least {MIN_TOKEN_LENGTH} characters")


class ServiceSettings(RegistrySettings):
    """Configuration of ``koopline serve`` (env prefix ``KOOPLINE_``)."""

    model_config = SettingsConfigDict(env_prefix="KOOPLINE_", extra="forbid",
                                      validate_default=True)

    # --- model (model_store, shipped_bundles, solver_cache: RegistrySettings) ------------
    model_version: str | None = Field(
        default=None, description="bundle version to serve (default: the registry's active one)")

    # --- network -------------------------------------------------------------------------
    host: str = Field(default="127.0.0.1", description="bind address of both servers")
    http_port: int = Field(default=8000, ge=0, le=65535)
    grpc_port: int = Field(default=50051, ge=0, le=65535)
    offload: Literal["auto", "always", "never"] = Field(
        default="auto", description="run stage posts (HTTP and gRPC) in worker threads: "
        "'auto' = when the state store does network I/O (Redis); inline on the servers' "
        "event loops otherwise")
    grpc_front: Literal["auto", "native", "python"] = Field(
        default="auto", description="the gRPC server: native, the compiled front "
        "(koopline-grpc-front, `koopline grpc-front build`; refuses calls it cannot serve in "
        "time at C++ cost), python, grpcio's asyncio server; auto: native where it is built")
    tools_dir: Path = Field(default_factory=default_tools_dir, description="where the "
                            "compiled gRPC front is built (as the CLI's compiled load tools)")
    grpc_front_exe: Path | None = Field(
        default=None, description="a prebuilt koopline-grpc-front to use as is instead of "
        "one built in tools_dir (an image without build tools: deploy/Dockerfile); it must "
        "speak this version's frame protocol (checked at start)")
    grpc_workers: int = Field(default=4, ge=1, le=256,
                              description="gRPC worker threads for offloaded stage posts")
    switch_interval_ms: float = Field(
        default=1.0, gt=0, description="Python's thread switch interval, ms: the longest a "
        "CPU-bound thread (a solve) holds the GIL against the event loop or a gRPC worker "
        "(Python's default 5 ms is as long as the whole latency budget)")

    # --- security ------------------------------------------------------------------------
    auth: Literal["on", "off"] = Field(
        default="on", description="'off' opens every endpoint (logged loudly at start)")
    api_tokens: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list,
        description="bearer tokens allowed to post measurements (comma-separated in env)")
    admin_token: SecretStr | None = Field(
        default=None, description="bearer token for model activation")
    max_body_bytes: int = Field(default=64 * 1024, ge=256, description="request size limit, bytes")
    http_front: bool = Field(
        default=True, description="serve well-formed stage posts below FastAPI (service/"
        "http_front.py: the same answers for about a third less CPU); off: through FastAPI's "
        "route only")

    # --- control -------------------------------------------------------------------------
    latency_budget_ms: float = Field(
        default=10.0, gt=0, description="wall-time deadline of one solve, milliseconds")
    controller_config: Path | None = Field(
        default=None, description="ControllerConfig file (TOML/JSON); default: its defaults")
    line_dir: Path | None = Field(
        default=None, description="folder of the lines' registered operating points and "
        "audit logs (durable; shared by every replica); default: <model_store>/lines")
    line_config: Path | None = Field(
        default=None, description="line config file (JSON): per line operating point, "
        "max_step, fallback, feedback and drift settings")
    line_refresh_s: float = Field(
        default=1.0, gt=0, description="a replica re-reads a line's registered operating "
        "point at most this long after a change it was not told about (no Redis notice)")
    lines: Annotated[list[str] | None, NoDecode] = Field(
        default=None,
        description="line ids accepted (comma-separated); default: any (each line id keeps "
        "its own latest reported settings)")

    advisory_lines: Annotated[list[str], NoDecode] = Field(
        default_factory=list,
        description="line ids run in advisory mode (comma-separated): their answers are "
        "marked advisory (the commands are recommendations); nothing else changes")

    # --- product state -------------------------------------------------------------------
    state_backend: Literal["memory", "redis"] = "memory"
    redis_url: str = "redis://127.0.0.1:6379/0"
    state_namespace: str = Field(
        default="koopline", pattern=r"^[A-Za-z0-9_.:-]{1,64}$",
        description="prefix of every Redis key (several deployments can share one Redis)")
    state_ttl_s: float = Field(
        default=3600.0, gt=0, description="seconds a product's state and idempotency "
        "records are kept after its last post")
    state_max_products: int = Field(
        default=DEFAULT_MAX_PRODUCTS, ge=1, description="memory store: products kept at most "
        "(the least recently updated is evicted beyond; ~3 KB each as JSON)")
    state_max_objects: int = Field(
        default=DEFAULT_MAX_OBJECTS, ge=0, description="memory store: the most recently updated products "
        "still in the line kept as objects (~14 KB each for the R2R line: their next post "
        "reads them without parsing); the others as JSON")

    # --- overload, deadlines and bounded waits (issue 17) ---------------------------------
    max_in_flight: int = Field(
        default=32, ge=1, le=10_000, description="stage posts admitted and not yet answered, "
        "per process (HTTP and gRPC together); one more is refused at once (HTTP 503 + "
        "Retry-After, gRPC RESOURCE_EXHAUSTED)")
    default_deadline_ms: float | None = Field(
        default=None, gt=0, description="a post's deadline, ms from its arrival, when the "
        "request names none (HTTP X-Deadline-Ms / Request-Timeout, the gRPC deadline); "
        "default: the latency budget.  A post that cannot start in time is refused at once")
    admission_headroom: float = Field(
        default=0.6, ge=0.0, le=0.9, description="the share of the time the posts ahead "
        "may take that admission on arrival keeps free for them to run slow: a post is "
        "refused at once when the posts in flight ahead of it, at their mean pace, would not "
        "fit in (1 - headroom) of what its deadline leaves after its own time and its wait "
        "(0.6: they may run 2.5 times slower than their mean; the posts ahead vary, and a "
        "host's slow spell slows all of them: one admitted to finish just in time would "
        "often be refused late or answered late)")
    grpc_max_pending: int = Field(
        default=32, ge=1, description="grpcio's server (grpc_front python) only: gRPC calls "
        "the gRPC core holds before the server picks them up; beyond, the core cancels a call "
        "at once (the wait there is invisible to the service)")
    redis_timeout_ms: float | None = Field(
        default=None, gt=0, description="Redis connect and socket timeout, ms (default: the "
        "latency budget)")
    state_breaker_s: float = Field(
        default=1.0, gt=0, description="after a state store failure, seconds posts are "
        "refused at once (503 state_unavailable) before the store is tried again")
    state_probe_s: float = Field(
        default=0.5, gt=0, description="seconds between background checks of the state store "
        "(reachable, epoch, product count): /readyz, /metrics and gRPC health read the last "
        "result and never wait on the store")
    http_header_timeout_s: float = Field(
        default=5.0, gt=0, description="an HTTP connection that has not sent a complete "
        "request head this long after it opened or began a request is closed")
    reuse_port: bool = Field(
        default=False, description="bind the HTTP and gRPC ports with SO_REUSEPORT, so that "
        "several serve processes on one host share them (the kernel spreads connections); "
        "they must then share product state (KOOPLINE_STATE_BACKEND=redis)")
    http_body_timeout_s: float = Field(
        default=5.0, gt=0, description="an HTTP request whose body is not complete this long "
        "after its head is closed (counted as status 408)")

    # --- process -------------------------------------------------------------------------
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    access_log: bool = Field(default=True, description="one JSON log line per request")
    drain_s: float = Field(
        default=1.0, ge=0, description="on SIGTERM: seconds reported not-ready before stopping")

    _split_lists = field_validator("api_tokens", "advisory_lines", mode="before")(comma_list)

    @field_validator("lines", mode="before")
    @classmethod
    def _split_lines(cls, v):
        return (comma_list(v) or None) if isinstance(v, str) else v

    @model_validator(mode="after")
    def _secrets(self) -> ServiceSettings:
        if self.auth == "on":
            if not self.api_tokens:
                raise ValueError(
                    "KOOPLINE_API_TOKENS is empty: set at least one bearer token "
                    "(or KOOPLINE_AUTH=off to run open, e.g. on a laptop)")
            for i, t in enumerate(self.api_tokens):
                _check_token(f"KOOPLINE_API_TOKENS[{i}]", t.get_secret_value())
        if self.admin_token is not None:
            _check_token("KOOPLINE_ADMIN_TOKEN", self.admin_token.get_secret_value())
            if any(self.admin_token.get_secret_value() == t.get_secret_value()
                   for t in self.api_tokens):
                raise ValueError("KOOPLINE_ADMIN_TOKEN must differ from every API token")
        return self

    @property
    def deadline_s(self) -> float:
        """A post's default deadline, seconds from its arrival."""
        return (self.default_deadline_ms or self.latency_budget_ms) / 1e3

    @property
    def redis_timeout_s(self) -> float:
        return (self.redis_timeout_ms or self.latency_budget_ms) / 1e3

    def api_token_values(self) -> list[str]:
        return [t.get_secret_value() for t in self.api_tokens]

    def describe(self) -> dict:
        """The settings for the start-up log line, with every secret reduced to a count."""
        d = self.model_dump(exclude={"api_tokens", "admin_token"}, mode="json")
        d["api_tokens"] = f"{len(self.api_tokens)} token(s)"
        d["admin_token"] = "set" if self.admin_token else "unset"
        d["redis_url"] = redact_url(self.redis_url)
        return d
