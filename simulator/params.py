"""The R2R plant's parameters: one typed, frozen object with units, and the operating point.

Defaults follow ``shared/design/r2r-plant.md`` (PET film on a lab line).  Arrays are
indexed by roller (0 = unwind, 1 = speed master, 2, 3 = rewind/pull) or by span/stage
(1..3, stored 0-based).
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

__all__ = ["CascadeGains", "NoiseParams", "OperatingPoint", "R2RParams"]


@dataclass(frozen=True)
class CascadeGains:
    """Low-level cascade gains (discrete, applied every ``sample_s``).

    Speed loop of roller i: ``u_i = u_ff,i + (J_i/R_i)·(kp_speed·e_v + I_v)``, with
    ``dI_v/dt = ki_speed·e_v`` and ``e_v`` [m/s] the speed error; the torque feed-forward
    ``u_ff`` is the measured web load plus friction at the line-speed reference.
    Tension loop of span k: speed trim ``δv = s_k·(kp_tension·e_t + I_t)``, ``dI_t/dt =
    ki_tension·e_t``, ``e_t`` [N] the tension error, ``s_k = −1`` for the unwind (span 1)
    and +1 for rollers 2, 3.
    """

    sample_s: float = 0.01
    """controller sample time [s] (100 Hz zero-order hold)"""
    kp_speed: float = 40.0
    """speed-loop proportional gain [1/s] (per unit J/R)"""
    ki_speed: float = 400.0
    """speed-loop integral gain [1/s²] (per unit J/R)"""
    kp_tension: float = 2.0e-4
    """tension-loop proportional gain [(m/s)/N]"""
    ki_tension: float = 3.0e-4
    """tension-loop integral gain [(m/s)/(N·s)]"""
    trim_max: float = 0.02
    """speed-trim limit of the tension loops [m/s]"""
    torque_max: float = 10.0
    """motor torque limit, symmetric [N·m]"""


@dataclass(frozen=True)
class NoiseParams:
    """Process and sensor noise.  ``process`` is the ±fraction of the paper's ±5 % noise.

    Process noise: band-limited (Ornstein-Uhlenbeck) multiplicative noise on every
    chamber's heating (``Γ_sp − Γ0``, bound ``process``, the paper's ±5 %) and on every
    motor torque (bound ``torque_ripple``), standard deviation half the bound, clipped to
    the bound, generated at ``rate_hz`` and held.  The torque ripple is far smaller than
    5 %: the web is stiff (AE/L = 3e4 N/m), so a ±5 % torque noise through the speed loops
    swings span tension by ±10 N (±30 um of pitch), far above what R2R lines show.
    Sensor noise: white Gaussian on every measured sample (standard deviations below).
    """

    process: float = 0.05
    """chamber-heating noise bound, fraction of Γ_sp − Γ0 [-]"""
    torque_ripple: float = 0.002
    """motor torque noise bound, fraction of the commanded torque [-]"""
    torque_corr_s: float = 1.0
    """correlation time of the torque noise [s]"""
    chamber_corr_s: float = 2.0
    """correlation time of the chamber-heating noise [s]"""
    rate_hz: float = 10.0
    """rate at which process noise is generated and held [Hz]"""
    speed_sd: float = 1.0e-4
    """speed sensor noise [m/s]"""
    torque_sd: float = 0.01
    """torque (motor current) sensor noise [N·m]"""
    tension_sd: float = 0.2
    """load-cell noise [N]"""
    temperature_sd: float = 0.1
    """chamber thermocouple noise [degC]"""
    pitch_sd_um: float = 1.0
    """pitch (registration camera) noise [um]"""

    def off(self) -> NoiseParams:
        """The same parameters with every noise source switched off."""
        return replace(
            self, process=0.0, torque_ripple=0.0, speed_sd=0.0, torque_sd=0.0, tension_sd=0.0,
            temperature_sd=0.0, pitch_sd_um=0.0,
        )


@dataclass(frozen=True)
class R2RParams:
    """Physical, control and numerical parameters of the three-span R2R line (SI units)."""

    width: float = 0.15
    """web width w [m]"""
    thickness: float = 50e-6
    """web thickness h [m]"""
    youngs_modulus: float = 4.0e9
    """E, machine direction [Pa]"""
    alpha: float = 6.0e-5
    """thermal expansion coefficient α [1/K]"""
    pitch0: float = 0.10
    """unstretched pitch l0 of a printed repeat [m]"""
    ambient: float = 25.0
    """ambient (room) temperature Γ0 [degC]"""
    span_length: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """span lengths L_1..L_3 [m]"""
    radius: tuple[float, float, float, float] = (0.10, 0.05, 0.05, 0.05)
    """roller radii R_0..R_3 [m]"""
    inertia: tuple[float, float, float, float] = (0.05, 0.03, 0.03, 0.03)
    """roller inertias J_0..J_3 [kg·m²]"""
    friction: tuple[float, float, float, float] = (5e-3, 5e-3, 5e-3, 5e-3)
    """viscous friction b_0..b_3 [N·m·s/rad]"""
    wound_in_tension: float = 30.0
    """tension the web was wound with on the unwind roll (sets ε_0 = t_w/AE) [N]"""
    tau_web: float = 2.0
    """web thermal time constant τ_w [s]"""
    tau_chamber: float = 30.0
    """chamber thermal time constant τ_c [s]"""
    nominal_line_speed: float = 0.10
    """line-speed reference v_r at the nominal operating point [m/s]"""
    nominal_tension: float = 30.0
    """stage-I tension set point at the nominal operating point [N]"""
    nominal_chamber: float = 50.0
    """chamber set points at the nominal operating point [degC]"""
    substeps: int = 2
    """fixed RK4 steps per controller sample (step = sample_s/substeps)"""
    record_s: float = 0.1
    """recording interval of the time series (a multiple of the controller sample) [s]"""
    gains: CascadeGains = field(default_factory=CascadeGains)
    noise: NoiseParams = field(default_factory=NoiseParams)

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, float) and not v > 0 and f.name != "ambient":
                raise ValueError(f"R2RParams.{f.name} must be > 0, got {v}")
        if self.substeps < 1:
            raise ValueError("R2RParams.substeps must be >= 1")
        ratio = self.record_s / self.gains.sample_s
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise ValueError("R2RParams.record_s must be a positive multiple of gains.sample_s")

    @property
    def area(self) -> float:
        """Cross-section A = w·h [m²]."""
        return self.width * self.thickness

    @property
    def ae(self) -> float:
        """Axial stiffness A·E [N]."""
        return self.area * self.youngs_modulus

    @property
    def wound_in_strain(self) -> float:
        """ε_0, strain of the web entering span 1 [-]."""
        return self.wound_in_tension / self.ae

    @property
    def record_every(self) -> int:
        """Controller samples per recorded sample."""
        return round(self.record_s / self.gains.sample_s)

    def without_noise(self) -> R2RParams:
        return replace(self, noise=self.noise.off())


@dataclass(frozen=True)
class OperatingPoint:
    """The set points of the line: what an operator (or the supervisor) chooses.

    ``tension_sp[k-1]`` is span k's tension set point t_k_sp [N]; ``chamber_sp[k-1]`` is
    chamber k's temperature set point Γ_k_sp [degC]; ``line_speed`` is the speed
    reference v_r of the master roller 1 [m/s].
    """

    line_speed: float
    tension_sp: tuple[float, float, float]
    chamber_sp: tuple[float, float, float]

    def __post_init__(self) -> None:
        if not self.line_speed > 0:
            raise ValueError(f"line_speed must be > 0 m/s, got {self.line_speed}")
        if len(self.tension_sp) != 3 or len(self.chamber_sp) != 3:
            raise ValueError("an operating point has three tension and three chamber set points")
        if any(not t > 0 for t in self.tension_sp):
            raise ValueError(f"tension set points must be > 0 N, got {self.tension_sp}")
