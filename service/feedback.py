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
  shifted by −b;
- the **gain correction** g (``feedback.max_gain`` > 0): the plant may answer the commands
  more or less strongly than the model (a thinner web stretches more per newton).  The
  regressor φ = ŷ − ŷ_op is the model's own predicted effect of the product's commanded
  inputs: its prediction minus the prediction with those inputs at the line's operating point
  (the measured inputs that follow them moved by the bundle's input coupling).  g is the
  exponentially weighted (``feedback.gain_lambda`` per product) least-squares slope of r on φ,
  with an intercept and a ridge of ``feedback.gain_prior`` products at φ = the quality's
  training std pulling it to 0 (so g moves only once the commands have varied by about the
  quality's spread), clipped to ±``max_gain``; b is then the EWMA of r − g·φ.  The plant's
  quality is predicted as ŷ + b + g·φ: in the feed-forward problem, prediction·(1 + g) −
  g·ŷ_op + b = target.  Commands that never vary leave g at 0, and b alone acts as before.  By default (``feedback.gate = drift``) only where the drift monitor finds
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
    max_gain: float = Field(
        default=0.5, ge=0, le=0.9, description="largest |gain correction| g [-]: the plant's "
        "response to the commands may be (1 ± max_gain) × the model's; 0: bias only")
    gain_lambda: float = Field(
        default=0.01, gt=0, le=1, description="forgetting weight per product of the gain "
        "estimate [-] (its memory ≈ 1/gain_lambda products: long enough for the commands to "
        "vary, the bias has its own lambda)")
    gain_prior: float = Field(
        default=1.0, gt=0, description="ridge of the gain estimate, in products whose "
        "commanded effect is one training std of the quality [-]")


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
    """b [quality unit]"""
    gain: float = 0.0
    """g [-]"""
    raw: float = 0.0
    corrected: float = 0.0
    stats: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    """exponentially weighted Σw, Σwφ, Σwφ², Σwr, Σwφr of the gain estimate"""

    def bound(self, fb: FeedbackConfig) -> float:
        return fb.max_correction * (self.spread if self.spread else 1.0)

    def predicted(self, effect: float) -> float:
        """The correction b + g·φ of a product whose commanded effect is φ = `effect`."""
        return self.correction + self.gain * effect

    def observe(self, residual: float, fb: FeedbackConfig, dr: DriftConfig,
                effect: float = 0.0) -> None:
        """One raw residual r and the product's commanded effect φ (see the module doc)."""
        corrected = residual - self.predicted(effect)
        if self.n == 0:
            self.raw, self.corrected = residual, corrected
        else:
            self.raw += dr.lambda_ * (residual - self.raw)
            self.corrected += dr.lambda_ * (corrected - self.corrected)
        if fb.max_gain > 0:
            self.gain = self._gain(residual, effect, fb)
        lim = self.bound(fb)
        r = residual - self.gain * effect
        c = r if self.n == 0 else self.correction + fb.lambda_ * (r - self.correction)
        self.correction = min(max(c, -lim), lim)
        self.n += 1

    def _gain(self, r: float, phi: float, fb: FeedbackConfig) -> float:
        keep = 1.0 - fb.gain_lambda
        s0, s1, s2, t0, t1 = (keep * v for v in self.stats)
        s0, s1, s2, t0, t1 = s0 + 1.0, s1 + phi, s2 + phi * phi, t0 + r, t1 + phi * r
        self.stats = (s0, s1, s2, t0, t1)
        ridge = fb.gain_prior * (self.spread if self.spread else 1.0) ** 2
        g = (t1 - s1 * t0 / s0) / (s2 - s1 * s1 / s0 + ridge)
        return min(max(g, -fb.max_gain), fb.max_gain)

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
                predicted: dict[str, float], fb: FeedbackConfig, dr: DriftConfig,
                reference: dict[str, float] | None = None) -> dict[str, float]:
        """Feed the measured qualities of one product's stage (`reference`: the model's
        predictions with its commanded inputs at the operating point, for the gain; None:
        φ = 0); returns the raw residuals."""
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
                ref = (reference or {}).get(q)
                f.observe(r, fb, dr, 0.0 if ref is None else predicted[q] - ref)
                out[q] = r
        return out

    def corrections(self, line_id: str, stages: range, fb: FeedbackConfig, dr: DriftConfig
                    ) -> dict[str, tuple[float, float]]:
        """quality -> (bias b, gain g) of the line's stages in `stages` (empty when disabled;
        with the drift gate, only qualities whose state is not ok)."""
        if not fb.enabled:
            return {}
        with self._lock:
            return {q: (f.correction, f.gain) for (line, k, q), f in self._q.items()
                    if line == line_id and k in stages and (f.correction or f.gain)
                    and (fb.gate == "always" or f.state(fb, dr) != "ok")}

    def reports(self, line_id: str) -> list[tuple[int, str, QualityFeedback]]:
        with self._lock:
            return [(k, q, QualityFeedback(**vars(f))) for (line, k, q), f in sorted(self._q.items())
                    if line == line_id]

    def worst_state(self, line_id: str, fb: FeedbackConfig, dr: DriftConfig) -> DriftState:
        states = [f.state(fb, dr) for _, _, f in self.reports(line_id)]
        return max(states, key=_RANK.__getitem__, default="ok")
