"""Typed settings of koopline's offline side and clients, read from ``KOOPLINE_*`` env vars.

Build one :class:`KooplineSettings` at the edge (the CLI) and pass what it holds in;
nothing else reads the environment.  Writable things default to the user's directories
(platformdirs), never to the installed package or the source tree:

- the bundle registry: ``user_data_dir('koopline')/models`` (the shipped reference bundles
  are its read-only fallback, see :mod:`koopline.model_store.registry`);
- datasets: ``user_data_dir('koopline')/datasets``;
- compiled controllers: ``user_cache_dir('koopline')/solvers``;
- compiled tools (the gRPC load generator): ``user_cache_dir('koopline')/tools``.

This module also checks the environment for ``KOOPLINE_*`` variables that no koopline
component reads (:func:`check_environment`): a typo in a deployment is an error, not a
silently ignored setting.
"""

from __future__ import annotations

import difflib
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Annotated

import platformdirs
from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

__all__ = ["ENV_PREFIX", "KooplineSettings", "UnknownVariableError", "check_environment",
           "default_registry_root", "default_solver_cache", "environment_names",
           "progress_disable", "unknown_variables"]

ENV_PREFIX = "KOOPLINE_"
_APP = "koopline"


def default_registry_root() -> Path:
    """The user's bundle registry: ``user_data_dir('koopline')/models``."""
    return Path(platformdirs.user_data_dir(_APP)) / "models"


def default_datasets_dir() -> Path:
    return Path(platformdirs.user_data_dir(_APP)) / "datasets"


def default_solver_cache() -> Path:
    """Compiled controllers: ``user_cache_dir('koopline')/solvers``."""
    return Path(platformdirs.user_cache_dir(_APP)) / "solvers"


def default_tools_dir() -> Path:
    return Path(platformdirs.user_cache_dir(_APP)) / "tools"


def progress_disable(progress: bool | None) -> bool | None:
    """tqdm's ``disable`` for a progress setting: None = a bar only on a terminal (tqdm's
    own test), True = always a bar, False = never."""
    return None if progress is None else not progress


def comma_list(v):
    """A comma-separated variable as a list of its non-empty, stripped items (lists pass)."""
    if isinstance(v, str):
        return [t.strip() for t in v.split(",") if t.strip()]
    return v


class RegistrySettings(BaseSettings):
    """What the offline side and the service share: where bundles and compiled controllers
    live (env prefix ``KOOPLINE_``)."""

    model_store: Path = Field(
        default_factory=default_registry_root,
        description="the user's bundle registry (default: user_data_dir('koopline')/models); "
        "publish and activate write here")
    shipped_bundles: bool = Field(
        default=True, description="fall back to the shipped reference bundles: versions "
        "not in model_store are looked up there, and their own active alias applies while "
        "model_store is empty")
    solver_cache: Path = Field(
        default_factory=default_solver_cache,
        description="compiled-controller cache directory (default: "
        "user_cache_dir('koopline')/solvers); processes may share it")


class KooplineSettings(RegistrySettings):
    """Settings of the CLI's offline commands and clients (env prefix ``KOOPLINE_``).

    The service's own settings are :class:`koopline.service.settings.ServiceSettings`
    (both share :class:`RegistrySettings`)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, extra="ignore",
                                      validate_default=True)

    tools_dir: Path = Field(default_factory=default_tools_dir,
                            description="build directory of the compiled load tools")
    datasets: Path = Field(default_factory=default_datasets_dir,
                           description="folder of the R2R datasets (<datasets>/r2r/train, "
                           "<datasets>/r2r/test)")
    api_token: SecretStr | None = Field(
        default=None, description="bearer token of the clients (closed loop, load test); "
        "default: the first of KOOPLINE_API_TOKENS")
    api_tokens: Annotated[list[SecretStr], NoDecode] = Field(
        default_factory=list, description="the service's tokens (comma-separated); the "
        "clients use the first when KOOPLINE_API_TOKEN is unset")
    loadtest_serve_log: Path | None = Field(
        default=None, description="log file of the `koopline serve` a load test spawns "
        "(default: a file in the temporary directory)")
    progress: bool | None = Field(
        default=None, description="progress bars: unset = only on a terminal; true/false "
        "= always/never")

    _split_tokens = field_validator("api_tokens", mode="before")(comma_list)

    def client_token(self) -> str | None:
        """The bearer token a client sends: KOOPLINE_API_TOKEN, else the first of
        KOOPLINE_API_TOKENS, else None."""
        if self.api_token is not None:
            return self.api_token.get_secret_value()
        return self.api_tokens[0].get_secret_value() if self.api_tokens else None

    def r2r_data(self, part: str) -> Path:
        """``<datasets>/r2r/<part>`` (part: train or test)."""
        return self.datasets / "r2r" / part


# --- unknown variables ---------------------------------------------------------------------

class UnknownVariableError(ValueError):
    """A ``KOOPLINE_*`` variable that no koopline component reads (most likely a typo)."""


def environment_names(classes: Iterable[type[BaseSettings]]) -> set[str]:
    """Every env variable the given settings classes read (derived from their fields)."""
    names = set()
    for cls in classes:
        prefix = cls.model_config.get("env_prefix", "")
        for name, field in cls.model_fields.items():
            alias = field.validation_alias
            names.add((alias if isinstance(alias, str) else prefix + name).upper())
    return names


def unknown_variables(known: set[str], environ: Mapping[str, str] | None = None
                      ) -> list[tuple[str, str | None]]:
    """``(variable, closest known one or None)`` for every ``KOOPLINE_*`` variable of
    `environ` (default: the process environment) not in `known`."""
    env = os.environ if environ is None else environ
    out = []
    for name in sorted(k for k in env if k.upper().startswith(ENV_PREFIX)):
        if name.upper() not in known:
            close = difflib.get_close_matches(name.upper(), sorted(known), n=1, cutoff=0.6)
            out.append((name, close[0] if close else None))
    return out


def check_environment(classes: Iterable[type[BaseSettings]],
                      environ: Mapping[str, str] | None = None) -> None:
    """Raise :class:`UnknownVariableError` naming every unknown ``KOOPLINE_*`` variable and
    the closest known one; `classes` are every settings class of koopline."""
    known = environment_names(classes)
    bad = unknown_variables(known, environ)
    if bad:
        parts = [f"{n} (did you mean {c}?)" if c else f"{n} (no known variable is close)"
                 for n, c in bad]
        raise UnknownVariableError(
            f"unknown environment variable{'s' if len(bad) > 1 else ''} {', '.join(parts)}: "
            "koopline reads no such setting (unset it, or fix its name)")
