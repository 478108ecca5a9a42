"""Product (web segment) tracking: each printed repeat's stage samples, with transport delays.

A product is one printed repeat: ``l0`` of unstretched web.  Product ``n`` of a trial has the
material coordinate ``p_n = p_first + n·l0`` (unstretched metres of web unwound since
t = 0; ``p_first`` is the first repeat still upstream of the middle of span 1 at t = 0).
Its stage-k sample is taken when it passes the middle of span k (where the stage's
tension and pitch sensors sit): the time at which the span's mid-span material coordinate
``c_k = (M_{k−1} + M_k)/2`` reaches ``p_n``.  Products therefore reach stage k+1 one
transport delay (≈ L/v) after stage k, whatever the line speed does meanwhile.

The measured values are the recorded plant variables interpolated to that time, plus
sensor noise (drawn in time order from the trial's sensor stream).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from koopline.simulator.line import STAGE_INPUTS, STAGE_QUALITIES, STAGE_SETPOINTS
from koopline.simulator.params import R2RParams
from koopline.simulator.plant import RECORD_NAMES

__all__ = ["ProductTracker", "StageBlock", "product_id"]

_IDX = {n: i for i, n in enumerate(RECORD_NAMES)}


def product_id(trial: int, n: int) -> str:
    """The id of product `n` of `trial`, unique across a dataset."""
    return f"t{trial:04d}-p{n:05d}"


def _sensor_sd(p: R2RParams, name: str) -> float:
    nz = p.noise
    if name.endswith("_sp"):
        return 0.0  # a set point is known, not measured
    if name.startswith(("v", "dv")):
        return nz.speed_sd
    if name.startswith("u"):
        return nz.torque_sd
    if name.startswith("Gamma"):
        return nz.temperature_sd
    if name.startswith("t"):
        return nz.tension_sd
    if name.startswith("l"):
        return nz.pitch_sd_um
    raise ValueError(f"no sensor model for {name!r}")


@dataclass(frozen=True)
class StageBlock:
    """Stage-k samples of several products of one trial, in time order."""

    stage: int
    """1-based stage"""
    product: np.ndarray
    """product index n within the trial (int)"""
    time_s: np.ndarray
    """sample time [s]"""
    inputs: np.ndarray
    """(m, len(STAGE_INPUTS[stage-1])) measured inputs, schema units"""
    qualities: np.ndarray
    """(m, 2) measured tension [N] and pitch [um]"""
    setpoints: np.ndarray
    """(m, len(STAGE_SETPOINTS[stage-1])) recorded set points (known, no sensor noise)"""
    true_qualities: np.ndarray
    """(m, 2) the plant's true tension [N] and pitch [um]: no sensor noise or offset"""


class ProductTracker:
    """Finds, incrementally, the stage samples of one trial's products in its recording."""

    def __init__(self, p: R2RParams, x0: np.ndarray, sensor_rng: np.random.Generator,
                 sensor_offset: dict[str, float] | None = None):
        m = x0[13:17]
        c1 = 0.5 * (m[0] + m[1])
        self.l0 = p.pitch0
        self.p_first = self.l0 * math.ceil(c1 / self.l0 - 1e-9)
        self.next_n = [0, 0, 0]
        self.rng = sensor_rng
        offset = dict(sensor_offset or {})
        self._cols = []
        self._sd = []
        self._offset = []
        for k in range(3):
            names = STAGE_INPUTS[k] + STAGE_QUALITIES[k]
            self._cols.append(np.array([_IDX[nm] for nm in names]))
            sd = np.array([_sensor_sd(p, nm) for nm in names])
            self._sd.append(sd)
            self._offset.append(np.array([offset.pop(nm, 0.0) for nm in names]))
        if offset:
            raise ValueError(f"sensor offsets for unknown measurements {sorted(offset)}")
        # set points are appended after the measured columns: the sensor noise drawn for the
        # measured ones is the same with or without them
        self._sp_cols = [np.array([_IDX[nm] for nm in STAGE_SETPOINTS[k]], dtype=int)
                         for k in range(3)]
        # dv_k is v_k − v_r: it carries v_k's sensor noise, not a second draw
        self._dv_of_v = [
            [(names.index(f"dv{i}"), names.index(f"v{i}")) for i in range(4)
             if f"dv{i}" in names]
            for names in (STAGE_INPUTS[k] + STAGE_QUALITIES[k] for k in range(3))
        ]

    def position(self, n: int) -> float:
        """Material coordinate of product `n` [m of unstretched web]."""
        return self.p_first + n * self.l0

    def collect(self, times: np.ndarray, rec: np.ndarray) -> list[StageBlock]:
        """New stage samples up to ``times[-1]``; `rec` is this trial's (T, len(RECORD_NAMES))
        recording.  Returns one block per stage (possibly empty)."""
        events = []  # (time, stage, n)
        for k in range(3):
            c = 0.5 * (rec[:, _IDX[f"M{k}"]] + rec[:, _IDX[f"M{k + 1}"]])
            n_max = math.floor((c[-1] - self.p_first) / self.l0 + 1e-12)
            ns = np.arange(self.next_n[k], n_max + 1)
            if len(ns):
                te = np.interp(self.p_first + ns * self.l0, c, times)
                events += [(t, k, n) for t, n in zip(te.tolist(), ns.tolist(), strict=True)]
                self.next_n[k] = n_max + 1
        events.sort()
        width = max(len(c) for c in self._cols)
        noise = self.rng.standard_normal((len(events), width))
        blocks = []
        for k in range(3):
            sel = [i for i, e in enumerate(events) if e[1] == k]
            te = np.array([events[i][0] for i in sel])
            ns = np.array([events[i][2] for i in sel], dtype=np.int64)
            ncol = len(self._cols[k])
            n_in = len(STAGE_INPUTS[k])
            if sel:
                true = _interp_rows(times, rec[:, self._cols[k]], te)
                z = noise[sel, :ncol] * self._sd[k]
                for dv, v in self._dv_of_v[k]:
                    z[:, dv] = z[:, v]
                vals = true + z + self._offset[k] if self._offset[k].any() else true + z
                sps = _interp_rows(times, rec[:, self._sp_cols[k]], te)
            else:
                true = vals = np.zeros((0, ncol))
                sps = np.zeros((0, len(self._sp_cols[k])))
            blocks.append(StageBlock(k + 1, ns, te, vals[:, :n_in], vals[:, n_in:], sps,
                                     true[:, n_in:]))
        return blocks


def _interp_rows(times: np.ndarray, values: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Linear interpolation of each column of `values` (T, V) at times `at` (m,)."""
    if len(times) == 1:
        return np.repeat(values[:1], len(at), axis=0)
    i = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 2)
    w = ((at - times[i]) / (times[i + 1] - times[i]))[:, None]
    return values[i] * (1.0 - w) + values[i + 1] * w
