"""The plant's physical steady-state relations, as pure functions.

These are the closed-form consequences of the plant equations in ``plant.py`` when every
derivative is zero and the cascade's integrators have settled (each span's tension equals
its set point, roller 1 runs at the line-speed reference).  The physics oracle of the
closed-loop study and the tests use them; the dynamic plant never calls them except to
start a trial at steady state.

Relations (span k = 1..3, roller i = 0..3):

- web temperature: ``θ_k = (a_k·θ_{k−1} + Γ_k/τ_w) / (a_k + 1/τ_w)``, ``a_k = v_{k−1}/L_k``,
  ``θ_0 = Γ0`` (the web enters at ambient);
- strain: ``ε_k = t_k/(AE) + α(θ_k − Γ0)``; pitch ``l_k = (1 + ε_k)·l0``;
- mass flow: ``v_k/(1 + ε_k)`` is the same for every span and equals ``v_0/(1 + ε_0)``;
- torques: ``u_0 = −R_0 t_1 + b_0 v_0/R_0``, ``u_i = R_i(t_i − t_{i+1}) + b_i v_i/R_i``,
  ``u_3 = R_3 t_3 + b_3 v_3/R_3``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from koopline.simulator.line import STAGE_INPUTS, STAGE_QUALITIES
from koopline.simulator.params import OperatingPoint, R2RParams

__all__ = [
    "SteadyState",
    "nominal_operating_point",
    "nominal_stage_values",
    "pitch",
    "registered_tensions",
    "steady_state",
    "tension_for_pitch",
    "web_temperature_for_pitch",
    "web_temperature_next",
]


@dataclass(frozen=True)
class SteadyState:
    """The plant at rest under an operating point (arrays: rollers 0..3 or spans 1..3)."""

    op: OperatingPoint
    speed: np.ndarray
    """roller surface speeds v_0..v_3 [m/s]"""
    torque: np.ndarray
    """motor torques u_0..u_3 [N·m]"""
    strain: np.ndarray
    """total strains ε_1..ε_3 [-]"""
    tension: np.ndarray
    """tensions t_1..t_3 [N]"""
    chamber: np.ndarray
    """chamber temperatures Γ_1..Γ_3 [degC]"""
    web_temperature: np.ndarray
    """web temperatures θ_1..θ_3 [degC]"""
    pitch: np.ndarray
    """pitch lengths l_1..l_3 [m]"""

    def stage_values(self) -> tuple[list[dict[str, float]], list[dict[str, float]]]:
        """The stage inputs X_k and qualities Y_k at this steady state, by schema name and
        in schema units (pitch in um), stages 1..3."""
        v = {f"v{i}": float(self.speed[i]) for i in range(4)}
        v |= {f"dv{i}": float(self.speed[i] - self.op.line_speed) for i in range(4)}
        v |= {f"u{i}": float(self.torque[i]) for i in range(4)}
        for k in range(3):
            v[f"Gamma{k + 1}"] = float(self.chamber[k])
            v[f"t{k + 1}_sp"] = float(self.op.tension_sp[k])
            v[f"t{k + 1}"] = float(self.tension[k])
            v[f"l{k + 1}"] = float(self.pitch[k] * 1e6)
        return ([{n: v[n] for n in names} for names in STAGE_INPUTS],
                [{n: v[n] for n in names} for names in STAGE_QUALITIES])


def pitch(p: R2RParams, tension, web_temperature):
    """The paper's pitch relation ``l = (t/AE + 1)·l0 + α(θ − Γ0)·l0`` [m]."""
    t = np.asarray(tension, dtype=float)
    th = np.asarray(web_temperature, dtype=float)
    return (t / p.ae + 1.0) * p.pitch0 + p.alpha * (th - p.ambient) * p.pitch0


def tension_for_pitch(p: R2RParams, pitch_m: float, web_temperature: float) -> float:
    """The tension [N] that gives pitch `pitch_m` [m] at `web_temperature` [degC]
    (:func:`pitch` solved for t)."""
    return p.ae * (pitch_m / p.pitch0 - 1.0 - p.alpha * (web_temperature - p.ambient))


def web_temperature_for_pitch(p: R2RParams, pitch_m: float, tension: float) -> float:
    """The web temperature [degC] that gives pitch `pitch_m` [m] under `tension` [N]
    (:func:`pitch` solved for θ)."""
    return ((pitch_m / p.pitch0 - 1.0) - tension / p.ae) / p.alpha + p.ambient


def web_temperature_next(p: R2RParams, span: int, theta_in: float, chamber: float,
                         upstream_speed: float) -> float:
    """Steady web temperature in `span` (1-based) [degC] for web entering at `theta_in`
    [degC] at `upstream_speed` [m/s] through a chamber at `chamber` [degC]: advection
    balances relaxation, θ = (a·θ_in + Γ/τ_w) / (a + 1/τ_w) with a = v/L."""
    a = upstream_speed / p.span_length[span - 1]
    return (a * theta_in + chamber / p.tau_web) / (a + 1.0 / p.tau_web)


def _web_temperatures(p: R2RParams, chamber: np.ndarray, upstream_speed: np.ndarray) -> np.ndarray:
    th = np.empty(3)
    prev = p.ambient
    for k in range(3):
        prev = web_temperature_next(p, k + 1, prev, chamber[k], upstream_speed[k])
        th[k] = prev
    return th


def steady_state(
    p: R2RParams, op: OperatingPoint, chamber_disturbance=(0.0, 0.0, 0.0)
) -> SteadyState:
    """Steady state of the controlled line at `op` (chamber offsets [K] added to Γ_sp)."""
    gamma = np.asarray(op.chamber_sp, dtype=float) + np.asarray(chamber_disturbance, dtype=float)
    t = np.asarray(op.tension_sp, dtype=float)
    eps0 = p.wound_in_strain
    v = np.full(4, op.line_speed)
    for _ in range(50):  # fixed point: θ depends on v, v on ε, ε on θ (weakly)
        th = _web_temperatures(p, gamma, v[:3])
        eps = t / p.ae + p.alpha * (th - p.ambient)
        flow = op.line_speed / (1.0 + eps[0])
        v_new = flow * np.concatenate([[1.0 + eps0], 1.0 + eps])
        if np.max(np.abs(v_new - v)) < 1e-15:
            v = v_new
            break
        v = v_new
    R = np.asarray(p.radius)
    b = np.asarray(p.friction)
    load = np.array([-R[0] * t[0], R[1] * (t[0] - t[1]), R[2] * (t[1] - t[2]), R[3] * t[2]])
    u = load + b * v / R
    return SteadyState(
        op=op, speed=v, torque=u, strain=eps, tension=t.copy(), chamber=gamma,
        web_temperature=th, pitch=(1.0 + eps) * p.pitch0,
    )


def registered_tensions(
    p: R2RParams, line_speed: float, tension1: float, chamber_sp, chamber_disturbance=(0, 0, 0)
) -> tuple[float, float, float]:
    """Tension set points (t1, t2, t3) [N] that make l1 = l2 = l3 in steady state.

    The web warms along the line (θ1 < θ2 < θ3 when all chambers are equal), so equal
    tensions give l2, l3 > l1; trimming t_k = t1 − AE·α·(θ_k − θ1) cancels that thermal
    offset.  θ does not depend on tension except through the (tiny) speed ratios, so a few
    fixed-point passes converge to machine precision.
    """
    t = [tension1, tension1, tension1]
    for _ in range(20):
        ss = steady_state(p, OperatingPoint(line_speed, tuple(t), tuple(chamber_sp)),
                          chamber_disturbance)
        th = ss.web_temperature
        t_new = [tension1] + [tension1 - p.ae * p.alpha * (th[k] - th[0]) for k in (1, 2)]
        if max(abs(a - b) for a, b in zip(t_new, t, strict=True)) < 1e-12:
            break
        t = t_new
    return (float(t_new[0]), float(t_new[1]), float(t_new[2]))


def nominal_operating_point(p: R2RParams | None = None) -> OperatingPoint:
    """The registered nominal line: v_r, t1 and Γ from `p`, t2, t3 trimmed so l1 = l2 = l3."""
    p = p or R2RParams()
    gamma = (p.nominal_chamber,) * 3
    t = registered_tensions(p, p.nominal_line_speed, p.nominal_tension, gamma)
    return OperatingPoint(line_speed=p.nominal_line_speed, tension_sp=t, chamber_sp=gamma)


def nominal_stage_values(
    p: R2RParams | None = None,
) -> tuple[list[dict[str, float]], list[dict[str, float]]]:
    """X_k and Y_k of stages 1..3 at the nominal (registered) operating point."""
    p = p or R2RParams()
    return steady_state(p, nominal_operating_point(p)).stage_values()
