"""Typed configuration of the feed-forward controller (config, not code).

Weights are unit-free: the objective is ``Σ q_j (ΔY_j / σ_j)² + Σ r_i (ΔX_i / s_i)²`` where
σ_j is quality j's scale (the model's training standard deviation of that quality) and s_i
is input i's scale (its schema ``max_delta`` if set, else the model's training standard
deviation of that input).  So q = r = 1 means "one scale of quality deviation costs as much
as one scale of adjustment".
"""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path
from typing import Literal

from koopline.model_store.schema import QualityTarget, validation_summary
from koopline.model_store.settings import default_solver_cache
from pydantic import BaseModel, ConfigDict, Field, ValidationError

__all__ = ["ControllerConfig"]


class ControllerConfig(BaseModel):
    """How the feed-forward OCP is formulated and solved.

    The defaults suit the R2R line: the fast path, the receding horizon N−k, the schema's
    targets (l2, l3 track l1) and Q weights, and a light R (1e-3) that keeps commands
    small without biasing the compensation by more than ≈ 0.1 %.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    solver: Literal["fast", "ipopt", "ipopt_compiled"] = Field(
        default="fast",
        description="fast: compiled projected Newton, Gauss-Newton or exact Hessian (the service path); "
        "ipopt: IPOPT on uncompiled CasADi MX (the paper's set-up); "
        "ipopt_compiled: IPOPT on C-compiled problem functions",
    )
    horizon: int | None = Field(
        default=None, ge=1, description="stages ahead to plan; None = receding horizon N−k"
    )
    q_weights: dict[str, float] = Field(
        default_factory=dict, description="quality name -> unit-free Q weight (overrides the schema's)"
    )
    r_weights: dict[str, float] = Field(
        default_factory=dict, description="controllable input name -> unit-free R weight"
    )
    r_default: float = Field(default=1e-3, ge=0, description="R weight of inputs not in r_weights")
    targets: dict[str, QualityTarget] = Field(
        default_factory=dict, description="quality name -> target (overrides the schema's)"
    )
    rate_limits: dict[str, float] = Field(
        default_factory=dict,
        description="input name -> max |ΔX − previous ΔX| in the input's unit (overrides the schema's)",
    )
    deadline_s: float = Field(default=0.005, gt=0, description="wall-time budget of one solve, s")
    cache_dir: Path | None = Field(
        default=None, description="compiled-solver cache; None = user_cache_dir('koopline')/solvers "
        "(the settings' solver_cache, KOOPLINE_SOLVER_CACHE, is passed in here)"
    )
    compile: bool = Field(default=True, description="C-compile the problem functions (else uncompiled)")
    compiler: str = Field(default="gcc", description="C compiler command ($CC overrides when set)")
    isa: Literal["auto", "baseline"] = Field(
        default="auto", description="auto: compile for x86-64-v3 (AVX2/FMA) where this CPU and "
        "the compiler have it, else the baseline; baseline: code for any CPU of the architecture")
    tolerance: float = Field(
        default=1e-9, gt=0, description="fast path: stop when the projected gradient (unit-free) is below"
    )
    max_iterations: int = Field(default=50, ge=1, description="fast path / IPOPT iteration cap")
    hessian: Literal["gauss_newton", "exact"] = Field(
        default="gauss_newton",
        description="fast path Hessian: gauss_newton (2JᵀWJ of the least-squares residuals: "
        "first derivatives only, positive semi-definite) or exact (Gauss-Newton plus the "
        "curvature of the mean path by one reverse sweep); objective and gradient are exact "
        "either way")
    fast_starts: int = Field(
        default=1, ge=1, description="fast path: starts (ΔX=0, then deterministic box points); best kept"
    )

    def resolved_cache_dir(self) -> Path:
        return self.cache_dir if self.cache_dir is not None else default_solver_cache()

    def resolved_compiler(self) -> str:
        return os.environ.get("CC") or self.compiler

    @classmethod
    def load(cls, path: str | Path) -> ControllerConfig:
        """Read a ``.json`` or ``.toml`` file; errors name the file and the field."""
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"controller config {path} does not exist")
        text = path.read_text()
        try:
            data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"controller config {path}: cannot parse ({e})") from None
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            raise ValueError(f"controller config {path}: {validation_summary(e)}") from None
