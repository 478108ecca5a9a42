"""The R2R plant: one right-hand side, the low-level cascade, and a vectorised simulation.

Continuous state (per trial, SI units), ``x`` of shape ``(17, n)`` for ``n`` trials:

==========  =====================================================================
rows        meaning
==========  =====================================================================
0..3        roller surface speeds v_0..v_3 [m/s]
4..6        total span strains ε_1..ε_3 (elastic + thermal) [-]
7..9        chamber temperatures Γ_1..Γ_3 [degC]
10..12      web temperatures θ_1..θ_3 [degC]
13..16      material (unstretched web length) that has passed rollers 0..3, M_0..M_3 [m]
==========  =====================================================================

Equations (``shared/design/r2r-plant.md``), span k between rollers k−1 and k:

- ``L_k dε_k/dt = v_k(1+ε_k) − v_{k−1}(1+ε_k)²/(1+ε_{k−1})`` (mass conservation), ε_0 the
  wound-in strain; ``dM_i/dt = v_i/(1+ε_i)`` so ``M_{k−1} − M_k = L_k/(1+ε_k)`` always;
- ``t_k = AE·max(0, ε_k − α(θ_k − Γ0))``;
- ``(J_i/R_i) dv_i/dt = R_i(t_{i+1} − t_i) + u_i − b_i v_i/R_i`` with ``t_0 = t_4 = 0``;
- ``τ_c dΓ_k/dt = Γ_k^in − Γ_k``, ``Γ_k^in = Γ_k^sp + d_k + n_k·(Γ_k^sp − Γ0)`` (set point,
  disturbance, process noise);
- ``dθ_k/dt = (v_{k−1}/L_k)(θ_{k−1} − θ_k) + (Γ_k − θ_k)/τ_w``, ``θ_0 = Γ0 + d_a`` (the web
  enters at room temperature; ``d_a`` is the room's drift from the nominal ambient, channel
  ``ambient_dist``; the thermal strain stays referred to the nominal Γ0, the temperature at
  which the repeat was printed).

Low-level control (:func:`cascade_step`), sampled every ``gains.sample_s`` with a zero-order
hold: roller 1 is the speed master (speed PI to the line-speed reference v_r); rollers
0, 2, 3 each hold the tension of the span they bound (0 → span 1, 2 → span 2, 3 → span 3)
with a tension PI that trims their speed reference, followed by the same speed PI.  Every
speed PI adds a torque feed-forward (measured web load plus friction at v_r).  Torques are
limited to ±``torque_max``; both loop levels use conditional integration (anti-windup).

Why this configuration (causality): in steady state the integrators force t_k = t_k_sp and
v_1 = v_r whatever happens elsewhere, so span k's tension depends on its own set point
only, and its strain/pitch on its tension and its web temperature θ_k, which depends on
chambers 1..k.  A change of t_k_sp or Γ_k_sp therefore moves the qualities of stage k and
later stages only (tested by perturbation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from koopline.simulator.params import OperatingPoint, R2RParams
from koopline.simulator.steady_state import steady_state
from scipy.signal import lfilter

__all__ = [
    "CHANNELS",
    "NX",
    "RECORD_NAMES",
    "LineSimulation",
    "ProcessNoise",
    "SetpointSchedule",
    "cascade_step",
    "plant_rhs",
    "rk4_hold_step",
    "solve_ivp_hold_step",
]

NX = 17
"""number of continuous states per trial"""

CHANNELS: tuple[str, ...] = (
    "line_speed",
    "t1_sp", "t2_sp", "t3_sp",
    "Gamma1_sp", "Gamma2_sp", "Gamma3_sp",
    "Gamma1_dist", "Gamma2_dist", "Gamma3_dist",
    "ambient_dist",
)
"""set-point channels: v_r [m/s], tension set points [N], chamber set points [degC],
chamber disturbances d_k added to the chamber input [K], room-temperature drift d_a from
the nominal ambient (the web's inlet temperature) [K]"""

_CH = {c: i for i, c in enumerate(CHANNELS)}

RECORD_NAMES: tuple[str, ...] = (
    "v0", "v1", "v2", "v3",
    "dv0", "dv1", "dv2", "dv3",
    "u0", "u1", "u2", "u3",
    "t1", "t2", "t3",
    "eps1", "eps2", "eps3",
    "l1", "l2", "l3",
    "Gamma1", "Gamma2", "Gamma3",
    "theta1", "theta2", "theta3",
    "M0", "M1", "M2", "M3",
    *CHANNELS,
)
"""recorded variables: speeds [m/s], speed deviations v_i − v_r [m/s], applied torques
[N·m], tensions [N], strains [-], pitches [um], chamber and web temperatures [degC],
material coordinates [m], and every set-point channel"""

NOISE_CHANNELS = 7  # torque u0..u3, chamber heating 1..3


@dataclass(frozen=True)
class _Consts:
    """Parameter arrays shaped for broadcasting against ``(rows, n)`` state blocks."""

    ae: float
    alpha: float
    ambient: float
    pitch0: float
    one_eps0: float
    L: np.ndarray  # (3, 1)
    R: np.ndarray  # (4, 1)
    J_over_R: np.ndarray  # (4, 1)
    R_over_J: np.ndarray  # (4, 1)
    b_over_R: np.ndarray  # (4, 1)
    inv_tau_c: float
    inv_tau_w: float

    @classmethod
    def of(cls, p: R2RParams) -> _Consts:
        R = np.asarray(p.radius, float)[:, None]
        J = np.asarray(p.inertia, float)[:, None]
        b = np.asarray(p.friction, float)[:, None]
        return cls(
            ae=p.ae, alpha=p.alpha, ambient=p.ambient, pitch0=p.pitch0,
            one_eps0=1.0 + p.wound_in_strain,
            L=np.asarray(p.span_length, float)[:, None],
            R=R, J_over_R=J / R, R_over_J=R / J, b_over_R=b / R,
            inv_tau_c=1.0 / p.tau_chamber, inv_tau_w=1.0 / p.tau_web,
        )


def _tensions(c: _Consts, x: np.ndarray) -> np.ndarray:
    return c.ae * np.maximum(x[4:7] - c.alpha * (x[10:13] - c.ambient), 0.0)


def plant_rhs(c: _Consts, x: np.ndarray, torque: np.ndarray, chamber_in: np.ndarray,
              inlet: np.ndarray | float | None = None) -> np.ndarray:
    """dx/dt for states `x` (17, n) under applied torques (4, n) [N·m], chamber inputs
    (3, n) [degC] and the web's inlet temperature θ_0 [degC] (default: the nominal
    ambient).  The one right-hand side of the plant: batch runs, the stepping API and the
    reference solver all call it."""
    v = x[0:4]
    eps = x[4:7]
    th = x[10:13]
    ope = 1.0 + eps
    flow = np.empty_like(v)  # unstretched web per second leaving roller i
    flow[0] = v[0] / c.one_eps0
    flow[1:] = v[1:] / ope
    deps = ope * (v[1:] - flow[:3] * ope) / c.L
    t = c.ae * np.maximum(eps - c.alpha * (th - c.ambient), 0.0)
    web = np.empty_like(v)  # web torque R_i (t_{i+1} − t_i), t_0 = t_4 = 0
    web[0] = t[0]
    web[1:3] = t[1:] - t[:2]
    web[3] = -t[2]
    dv = c.R_over_J * (c.R * web + torque - c.b_over_R * v)
    dgam = (chamber_in - x[7:10]) * c.inv_tau_c
    th_up = np.empty_like(th)
    th_up[0] = c.ambient if inlet is None else inlet
    th_up[1:] = th[:2]
    dth = v[:3] / c.L * (th_up - th) + (x[7:10] - th) * c.inv_tau_w
    return np.concatenate((dv, deps, dgam, dth, flow))


_TRIM_SIGN = np.array([-1.0, 1.0, 1.0])[:, None]  # unwind lowers its speed to raise t1
_TRIM_ROLLERS = [0, 2, 3]  # roller holding the tension of span 1, 2, 3


def cascade_step(
    c: _Consts,
    g,
    x: np.ndarray,
    line_speed: np.ndarray,
    tension_sp: np.ndarray,
    i_speed: np.ndarray,
    i_tension: np.ndarray,
    torque_noise: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One controller sample.  Returns (applied torque (4, n) [N·m], commanded torque,
    new speed integrators (4, n) [m/s²·s], new tension integrators (3, n) [m/s])."""
    v = x[0:4]
    t = _tensions(c, x)
    e_t = tension_sp - t
    trim_raw = _TRIM_SIGN * (g.kp_tension * e_t + i_tension)
    trim = np.clip(trim_raw, -g.trim_max, g.trim_max)
    vref = np.empty_like(v)
    vref[1] = line_speed
    vref[_TRIM_ROLLERS] = line_speed + trim
    e_v = vref - v
    load = np.empty_like(v)  # −R_i (t_{i+1} − t_i): torque that balances the web
    load[0] = -t[0]
    load[1:3] = t[:2] - t[1:]
    load[3] = t[2]
    u_raw = c.R * load + c.b_over_R * line_speed + c.J_over_R * (g.kp_speed * e_v + i_speed)
    umax = g.torque_max
    u_cmd = np.clip(u_raw, -umax, umax)
    sat_v = ((u_raw > umax) & (e_v > 0)) | ((u_raw < -umax) & (e_v < 0))
    i_speed = i_speed + np.where(sat_v, 0.0, g.ki_speed * g.sample_s * e_v)
    push = _TRIM_SIGN * e_t  # the direction the trim wants to move
    sat_t = ((trim_raw > g.trim_max) & (push > 0)) | ((trim_raw < -g.trim_max) & (push < 0))
    sat_t |= sat_v[_TRIM_ROLLERS] & (np.sign(e_v[_TRIM_ROLLERS]) == np.sign(push))
    i_tension = i_tension + np.where(sat_t, 0.0, g.ki_tension * g.sample_s * e_t)
    u_app = np.clip(u_cmd * (1.0 + torque_noise), -umax, umax)
    return u_app, u_cmd, i_speed, i_tension


class SetpointSchedule:
    """Set-point channels of ``n`` trials as a base value plus ramps, evaluated vectorised.

    A change of channel c at ``at_s`` with ``ramp_s`` moves the channel linearly from the
    value it has at ``at_s`` to ``value`` within ``ramp_s`` seconds (``ramp_s = 0``: a step,
    in force from ``at_s``).  A ramp still in progress at ``at_s`` stops there, so every
    channel is piecewise linear and passes through the values it was given.  Changes of
    one channel are scheduled in time order.
    """

    def __init__(self, base: np.ndarray):
        base = np.asarray(base, float)
        if base.ndim != 2 or base.shape[0] != len(CHANNELS):
            raise ValueError(f"base must have shape ({len(CHANNELS)}, n)")
        self.base = base.copy()
        self.n = base.shape[1]
        # per trial: [channel index, t0, ramp, delta]
        self._events: list[list[list]] = [[] for _ in range(self.n)]
        self._arrays = None

    def add(self, trial: int, channel: str, at_s: float, value: float, ramp_s: float = 0.0):
        """Schedule an absolute change of `channel` (see the class doc) for one trial."""
        if channel not in _CH:
            raise ValueError(f"unknown set-point channel {channel!r}; expected one of {CHANNELS}")
        if not (np.isfinite(value) and np.isfinite(at_s) and at_s >= 0 and ramp_s >= 0):
            raise ValueError(
                f"{channel}: change needs finite value, at_s >= 0 and ramp_s >= 0 "
                f"(got value={value}, at_s={at_s}, ramp_s={ramp_s})"
            )
        ci = _CH[channel]
        mine = [e for e in self._events[trial] if e[0] == ci]
        if mine and max(e[1] for e in mine) > at_s:
            raise ValueError(f"{channel}: changes must be scheduled in time order "
                             f"(a change at {max(e[1] for e in mine)} s exists, got {at_s} s)")
        current = self.value(trial, channel, at_s)
        for e in mine:  # stop a ramp in progress where it is now
            if e[2] > 0 and e[1] + e[2] > at_s:
                done = (at_s - e[1]) / e[2]
                e[2], e[3] = at_s - e[1], e[3] * done
        self._events[trial] = [e for e in self._events[trial] if not (e[0] == ci and
                               e[2] == 0 and e[3] == 0 and e[1] == at_s)]
        self._events[trial].append([ci, float(at_s), float(ramp_s), float(value) - current])
        self._arrays = None

    def value(self, trial: int, channel: str, at_s: float) -> float:
        """Value of `channel` of `trial` at `at_s` [s]."""
        ci = _CH[channel]
        v = float(self.base[ci, trial])
        for c, t0, ramp, d in self._events[trial]:
            if c == ci and at_s >= t0:
                v += d if ramp == 0 or at_s >= t0 + ramp else d * (at_s - t0) / ramp
        return v

    def _build(self):
        per_channel = [
            [[e for e in ev if e[0] == ci] for ev in self._events] for ci in range(len(CHANNELS))
        ]
        rows_t0, rows_inv, rows_off, rows_d, sel = [], [], [], [], []
        for ci, lists in enumerate(per_channel):
            k = max((len(lst) for lst in lists), default=0)
            for j in range(k):
                t0 = np.zeros(self.n)
                inv = np.ones(self.n)
                off = np.zeros(self.n)
                d = np.zeros(self.n)
                for tr, lst in enumerate(lists):
                    if j < len(lst):
                        _, t0[tr], ramp, d[tr] = lst[j]
                        if ramp > 0:
                            inv[tr] = 1.0 / ramp
                        else:
                            inv[tr], off[tr] = 1e12, 1.0
                rows_t0.append(t0)
                rows_inv.append(inv)
                rows_off.append(off)
                rows_d.append(d)
                sel.append(ci)
        if not sel:
            self._arrays = ()
            return
        S = np.zeros((len(CHANNELS), len(sel)))
        S[sel, np.arange(len(sel))] = 1.0
        self._arrays = (np.array(rows_t0), np.array(rows_inv), np.array(rows_off),
                        np.array(rows_d), S)

    def value_at(self, t: float) -> np.ndarray:
        """All channels at time `t` [s], shape (len(CHANNELS), n)."""
        if self._arrays is None:
            self._build()
        if not self._arrays:
            return self.base
        t0, inv, off, d, S = self._arrays
        frac = np.clip((t - t0) * inv + off, 0.0, 1.0)
        return self.base + S @ (d * frac)


class ProcessNoise:
    """Band-limited process noise of one trial: an Ornstein-Uhlenbeck process per channel
    (torques u0..u3, chamber heating 1..3) sampled at ``rate_hz``, standard deviation half
    its bound, clipped to the bound (see :class:`simulator.params.NoiseParams`).  Blocks drawn one after another continue one
    stream, so a batch run and a stepped run with the same seed see the same noise."""

    def __init__(self, p: R2RParams, rng: np.random.Generator):
        nz = p.noise
        self.rng = rng
        self.bound = np.array([nz.torque_ripple] * 4 + [nz.process] * 3)
        self.sd = self.bound / 2.0
        dt = 1.0 / nz.rate_hz
        corr = np.array([nz.torque_corr_s] * 4 + [nz.chamber_corr_s] * 3)
        self.phi = np.exp(-dt / corr)
        self.state = self.sd * rng.standard_normal(NOISE_CHANNELS)

    def draw(self, m: int) -> np.ndarray:
        """The next `m` samples, shape (m, 7)."""
        xi = self.rng.standard_normal((m, NOISE_CHANNELS))
        if not self.sd.any():
            return np.zeros((m, NOISE_CHANNELS))
        out = np.empty((m, NOISE_CHANNELS))
        for ch in range(NOISE_CHANNELS):
            phi = self.phi[ch]
            q = self.sd[ch] * np.sqrt(1.0 - phi * phi)
            out[:, ch], _ = lfilter([q], [1.0, -phi], xi[:, ch], zi=[phi * self.state[ch]])
            self.state[ch] = out[-1, ch]
        return np.clip(out, -self.bound, self.bound)


def rk4_hold_step(c: _Consts, x, torque, chamber_in, dt: float, substeps: int,
                  inlet=None) -> np.ndarray:
    """Integrate `dt` [s] with inputs held, in `substeps` classical RK4 steps."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = plant_rhs(c, x, torque, chamber_in, inlet)
        k2 = plant_rhs(c, x + 0.5 * h * k1, torque, chamber_in, inlet)
        k3 = plant_rhs(c, x + 0.5 * h * k2, torque, chamber_in, inlet)
        k4 = plant_rhs(c, x + h * k3, torque, chamber_in, inlet)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def solve_ivp_hold_step(c: _Consts, x, torque, chamber_in, dt: float, substeps: int,
                        inlet=None, rtol: float = 1e-11, atol: float = 1e-13) -> np.ndarray:
    """Reference for :func:`rk4_hold_step`: the same interval with scipy's DOP853 at
    tight tolerance (`substeps` ignored)."""
    from scipy.integrate import solve_ivp

    shape = x.shape

    def f(_t, y):
        return plant_rhs(c, y.reshape(shape), torque, chamber_in, inlet).ravel()

    sol = solve_ivp(f, (0.0, dt), x.ravel(), method="DOP853", rtol=rtol, atol=atol)
    if not sol.success:
        raise RuntimeError(f"reference integration failed: {sol.message}")
    return sol.y[:, -1].reshape(shape)


def _initial_state(p: R2RParams, op: OperatingPoint):
    """Continuous state and integrators of the controlled line at rest at `op`."""
    ss = steady_state(p, op)
    x = np.empty(NX)
    x[0:4] = ss.speed
    x[4:7] = ss.strain
    x[7:10] = ss.chamber
    x[10:13] = ss.web_temperature
    m = np.zeros(4)
    for k in range(3):
        m[k + 1] = m[k] - p.span_length[k] / (1.0 + ss.strain[k])
    x[13:17] = m
    R = np.asarray(p.radius)
    J = np.asarray(p.inertia)
    b = np.asarray(p.friction)
    vr = op.line_speed
    i_speed = b * (ss.speed - vr) / R / (J / R)
    i_tension = _TRIM_SIGN[:, 0] * (ss.speed[_TRIM_ROLLERS] - vr)
    return x, i_speed, i_tension


def operating_point_channels(op: OperatingPoint) -> np.ndarray:
    """The set-point channel vector (len(CHANNELS),) of an operating point, no disturbance."""
    return np.array([op.line_speed, *op.tension_sp, *op.chamber_sp, 0.0, 0.0, 0.0, 0.0])


class LineSimulation:
    """``n`` independent trials of the line integrated together as one vectorised state.

    Fixed-step RK4 (``params.substeps`` steps per controller sample) between controller
    samples; the controller, set points and process noise are held over each sample
    (zero-order hold).  Every ``params.record_s`` the state and every derived variable is
    recorded (see :data:`RECORD_NAMES`); a record at time t holds the state at t and the
    torque applied during the controller sample that ended at t.
    """

    def __init__(
        self,
        p: R2RParams,
        initial: list[OperatingPoint],
        schedule: SetpointSchedule,
        noise: list[ProcessNoise],
        hold_step=None,
    ):
        if not (len(initial) == schedule.n == len(noise) >= 1):
            raise ValueError("initial, schedule and noise must describe the same trials")
        self.p = p
        self.hold_step = hold_step or rk4_hold_step
        self.c = _Consts.of(p)
        self.n = len(initial)
        self.schedule = schedule
        self.noise = noise
        xs, iv, it = zip(*(_initial_state(p, op) for op in initial), strict=True)
        self.x = np.array(xs).T.copy()
        self.x0 = self.x.copy()
        self.i_speed = np.array(iv).T.copy()
        self.i_tension = np.array(it).T.copy()
        self.tick = 0
        self._noise_buf = np.zeros((0, NOISE_CHANNELS, self.n))
        self._noise_first = 0  # noise sample index of _noise_buf[0]
        # recorded rows in buffers that double when full: recording() is a view, not a copy
        # of everything so far (the closed loop asks for it every step)
        self._n_rec = 0
        self._times = np.empty(0)
        self._records = np.empty((0, len(RECORD_NAMES), self.n))
        sp = schedule.value_at(0.0)
        u0, _, _, _ = cascade_step(self.c, p.gains, self.x, sp[0], sp[1:4], self.i_speed,
                                   self.i_tension, np.zeros((4, self.n)))
        self._record(sp, u0)

    @property
    def time_s(self) -> float:
        return self.tick * self.p.gains.sample_s

    def _noise_at(self, t: float) -> np.ndarray:
        idx = int(np.floor(t * self.p.noise.rate_hz + 1e-9))
        while idx - self._noise_first >= self._noise_buf.shape[0]:
            self._noise_first += self._noise_buf.shape[0]
            self._noise_buf = np.stack([nz.draw(1000) for nz in self.noise], axis=2)
        return self._noise_buf[idx - self._noise_first]

    def _record(self, sp: np.ndarray, u: np.ndarray) -> None:
        c, x = self.c, self.x
        t = _tensions(c, x)
        row = np.concatenate((
            x[0:4], x[0:4] - sp[0], u, t, x[4:7], (1.0 + x[4:7]) * c.pitch0 * 1e6,
            x[7:10], x[10:13], x[13:17], sp,
        ))
        i = self._n_rec
        self._reserve(i + 1)
        self._times[i], self._records[i] = self.time_s, row
        self._n_rec = i + 1

    def _reserve(self, rows: int) -> None:
        """Room for at least `rows` records in all: when short, one reallocation to `rows`
        or twice the room so far, whichever is more (the rows so far copied over)."""
        cap = len(self._times)
        if rows <= cap:
            return
        cap = max(rows, 2 * cap, 64)
        i = self._n_rec
        times, records = np.empty(cap), np.empty((cap, *self._records.shape[1:]))
        if i:
            times[:i], records[:i] = self._times[:i], self._records[:i]
        self._times, self._records = times, records

    def advance(self, ticks: int, progress=None) -> None:
        """Integrate `ticks` controller samples."""
        p, c, g = self.p, self.c, self.p.gains
        every = p.record_every
        # a long run (a campaign chunk) allocates its records once, exactly
        self._reserve(self._n_rec + (self.tick % every + ticks) // every)
        for _ in range(ticks):
            t = self.time_s
            sp = self.schedule.value_at(t)
            nz = self._noise_at(t)
            u, _, self.i_speed, self.i_tension = cascade_step(
                c, g, self.x, sp[0], sp[1:4], self.i_speed, self.i_tension, nz[:4]
            )
            gamma_sp = sp[4:7]
            chamber_in = gamma_sp + sp[7:10] + nz[4:7] * (gamma_sp - c.ambient)
            # the room's drift enters only when a trial has one (bit-identical otherwise)
            inlet = c.ambient + sp[10] if sp[10].any() else None
            self.x = self.hold_step(c, self.x, u, chamber_in, g.sample_s, p.substeps, inlet)
            self.tick += 1
            if self.tick % every == 0:
                self._record(self.schedule.value_at(self.time_s), u)
            if progress is not None and self.tick % 100 == 0:
                progress(1.0)

    def recording(self) -> tuple[np.ndarray, np.ndarray]:
        """(times (T,) [s], values (T, len(RECORD_NAMES), n)): read-only views of the rows
        recorded so far (later records never change them)."""
        times, values = self._times[:self._n_rec], self._records[:self._n_rec]
        times.flags.writeable = values.flags.writeable = False
        return times, values
