"""Measured quality feeds back: EWMA bias correction and the drift monitor (plant-floor.md §3).

Per line, stage and quality the service keeps, from the qualities gateways measure:

- the **raw residual** r = measured − predicted (the model's own prediction for that product,
  before any correction) and its EWMA m_raw (weight ``drift.lambda_``);
- the **correction** b, an EWMA of r with weight ``feedback.lambda_`` (started at the first
  residual), clipped to ±``feedback.max_correction`` × the quality's spread in the training
  data (its training std; the quality's unit where the bundle records none): a plant further
  from the model than the whole range the model was trained on is not one a bias can fix.
  b is added to the predictions of later
  products (an EWMA run-to-run controller); in the feed-forward problem that is the target
  shifted by −b.  By default (``feedback.gate = drift``) only where the drift monitor finds
  the bias significant (state not ``ok``): on a plant that matches the model a correction
  would only feed the residuals' noise into the commands;
- the **drift z-score** z = m_raw / sd(m_raw): m_raw's size in units of its own standard
  deviation were the residuals the bundle's validation residuals (white, std σ).  m_raw
  starts at the first residual, so after n residuals sd² = σ²·(V + (1−λ)^(2(n−1))·(1 − V))
  with V = λ/(2−λ) (exact from the first sample on, so a state needs only a few samples);
  σ = the bundle's ``test_nrmse`` of the quality × the quality's training std.

State: ``ok`` while |z| < ``drift.z_drifting``; ``drifting`` beyond it (the raw residual is
before correction, so the state stays ``drifting`` as long as the plant differs from the
model, however well the correction holds the deviation: the corrected residual is reported
beside it); ``out_of_model`` when |m_raw| exceeds what the correction may hold (the bound).
A state needs ``drift.min_samples`` measurements.  Everything resets when the served model
changes (its residuals are another model's).  State is per process (see service/README.md).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = ["DriftConfig", "FeedbackConfig", "QualityFeedback", "QualityMonitor"]

DriftState = Literal["ok", "drifting", "out_of_model"]
_RANK = {"ok": 0, "drifting": 1, "out_of_model": 2}


class FeedbackConfig(BaseModel):
    """Bias correction of one line."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    enabled: bool = Field(default=True, description="add the correction to predictions")
    gate: Literal["drift", "always"] = Field(
        default="drift", description="drift: correct only a quality whose drift state is not "
        "ok (a bias the monitor finds significant; on a plant that matches the model the "
        "correction would only add the residuals' noise to the commands); always: correct "
        "every quality")
    lambda_: float = Field(default=0.3, gt=0, le=1, alias="lambda",
                           description="EWMA weight of the newest residual [-]")
    max_correction: float = Field(
        default=1.0, gt=0, description="largest |correction|, as a multiple of the quality's "
        "spread in the training data (its training std; the quality's unit where the bundle "
        "records none)")


class DriftConfig(BaseModel):
    """Drift monitor of one line."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    lambda_: float = Field(default=0.05, gt=0, le=1, alias="lambda",
                           description="EWMA weight of the raw residual [-]")
    z_drifting: float = Field(default=5.0, gt=0, description="|z| from which a quality drifts")
    min_samples: int = Field(default=5, ge=1, description="measurements before any state")
    policy: Literal["warn", "hold"] = Field(
        default="warn", description="warn: flag answers; hold: ΔX = 0 (flagged) while drifting")


@dataclass
class QualityFeedback:
    """The running figures of one line/stage/quality (see the module doc)."""

    sigma: float | None
    """validation residual std [quality unit], None if the bundle has none"""
    spread: float | None = None
    """the quality's std in the training data [quality unit], None if the bundle has none"""
    n: int = 0
    correction: float = 0.0
    raw: float = 0.0
    corrected: float = 0.0

    def bound(self, fb: FeedbackConfig) -> float:
        return fb.max_correction * (self.spread if self.spread else 1.0)

    def observe(self, residual: float, fb: FeedbackConfig, dr: DriftConfig) -> None:
        corrected = residual - self.correction
        if self.n == 0:
            self.raw, self.corrected = residual, corrected
        else:
            self.raw += dr.lambda_ * (residual - self.raw)
            self.corrected += dr.lambda_ * (corrected - self.corrected)
        lim = self.bound(fb)
        c = residual if self.n == 0 else self.correction + fb.lambda_ * (residual - self.correction)
        self.correction = min(max(c, -lim), lim)
        self.n += 1

    def z(self, dr: DriftConfig) -> float | None:
        if not self.sigma or not self.n:
            return None
        v = dr.lambda_ / (2.0 - dr.lambda_)
        v += (1.0 - dr.lambda_) ** (2 * (self.n - 1)) * (1.0 - v)
        return self.raw / (self.sigma * math.sqrt(v))

    def state(self, fb: FeedbackConfig, dr: DriftConfig) -> DriftState:
        z = self.z(dr)
        if z is None or self.n < dr.min_samples:
            return "ok"
        if abs(self.raw) > self.bound(fb):
            return "out_of_model"
        return "drifting" if abs(z) >= dr.z_drifting else "ok"


class QualityMonitor:
    """Feedback and drift of every line, for one served model (thread-safe)."""

    def __init__(self, sigma: dict[tuple[int, str], float | None],
                 spread: dict[tuple[int, str], float | None] | None = None) -> None:
        self.sigma = sigma
        """(stage, quality) -> validation residual std of the served bundle"""
        self.spread = spread or {}
        """(stage, quality) -> the quality's training std in the served bundle"""
        self._q: dict[tuple[str, int, str], QualityFeedback] = {}
        self._lock = threading.Lock()

    def observe(self, line_id: str, stage: int, measured: dict[str, float],
                predicted: dict[str, float], fb: FeedbackConfig, dr: DriftConfig
                ) -> dict[str, float]:
        """Feed the measured qualities of one product's stage; returns the raw residuals."""
        out = {}
        with self._lock:
            for q, v in measured.items():
                if q not in predicted:
                    continue
                key = (line_id, stage, q)
                f = self._q.get(key)
                if f is None:
                    f = self._q[key] = QualityFeedback(self.sigma.get((stage, q)),
                                                       self.spread.get((stage, q)))
                r = v - predicted[q]
                f.observe(r, fb, dr)
                out[q] = r
        return out

    def corrections(self, line_id: str, stages: range, fb: FeedbackConfig, dr: DriftConfig
                    ) -> dict[str, float]:
        """quality -> correction of the line's stages in `stages` (empty when disabled; with
        the drift gate, only qualities whose state is not ok)."""
        if not fb.enabled:
            return {}
        with self._lock:
            return {q: f.correction for (line, k, q), f in self._q.items()
                    if line == line_id and k in stages and f.correction
                    and (fb.gate == "always" or f.state(fb, dr) != "ok")}

    def reports(self, line_id: str) -> list[tuple[int, str, QualityFeedback]]:
        with self._lock:
            return [(k, q, QualityFeedback(**vars(f))) for (line, k, q), f in sorted(self._q.items())
                    if line == line_id]

    def worst_state(self, line_id: str, fb: FeedbackConfig, dr: DriftConfig) -> DriftState:
        states = [f.state(fb, dr) for _, _, f in self.reports(line_id)]
        return max(states, key=_RANK.__getitem__, default="ok")
