"""The R2R line's stage schema, built in code from the simulator's own variable lists.

Stage k is span k.  Inputs X_k are the paper's Table 2 plus each span's tension set point;
qualities Y_k are the span tension t_k [N] and the pitch l_k [um].  Controllable inputs
(decision variables of the feed-forward controller) and how a command reaches the plant:

- ``t2_sp``, ``t3_sp`` [N]: the tension set points of spans 2 and 3.  The tension PI of the
  span's downstream roller honours them in steady state (a lasting torque trim
  Δu ≈ R·Δt on that roller).  A command sets the set point.
- ``Gamma2``, ``Gamma3`` [degC]: chamber temperatures.  A command ΔΓ_k is applied to the
  chamber's **set point** ``Gamma{k}_sp``, which the chamber follows with lag τ_c; the
  measured Γ_k reaches it in steady state.

:data:`COMMAND_CHANNEL` maps each controllable input to the plant channel it moves.

``r2r_schema(chamber_setpoints=True)`` (format 2) records the chamber set points
``Gamma2_sp``, ``Gamma3_sp`` beside the measured ``Gamma2``, ``Gamma3`` and makes the set
points the controllable inputs (``lag_s`` = τ_c: the measured temperature follows with that
lag), with every controllable input's ``nominal`` (the registered operating point) and a
``max_step`` between consecutive products.
"""

from __future__ import annotations

from koopline.model_store.schema import Input, Quality, QualityTarget, Stage, StageSchema
from koopline.simulator.line import STAGE_INPUTS, STAGE_QUALITIES, STAGE_SETPOINTS
from koopline.simulator.params import R2RParams

__all__ = ["COMMAND_CHANNEL", "actuator_lags", "r2r_schema"]

COMMAND_CHANNEL: dict[str, str] = {
    "t2_sp": "t2_sp",
    "t3_sp": "t3_sp",
    "Gamma2": "Gamma2_sp",
    "Gamma3": "Gamma3_sp",
    "Gamma2_sp": "Gamma2_sp",
    "Gamma3_sp": "Gamma3_sp",
}
"""controllable input name -> the set-point channel of :class:`simulator.R2RPlant` it sets"""


def actuator_lags(chamber_setpoints: bool = False, params: R2RParams | None = None
                  ) -> dict[str, float]:
    """Controllable input of ``r2r_schema(chamber_setpoints)`` -> the time constant [s] with
    which the plant follows a command on it: the chambers τ_c (a command moves the chamber's
    set point; its temperature follows in first order), the tension set points 0 (the span's
    tension loop reaches 90 % of a step in ≈ 0.3 s, within the closed loop's lead).  What a
    line config declares as ``lag_s`` for this line."""
    p = params or R2RParams()
    names = ("Gamma2_sp", "Gamma3_sp") if chamber_setpoints else ("Gamma2", "Gamma3")
    return {**dict.fromkeys(names, float(p.tau_chamber)), "t2_sp": 0.0, "t3_sp": 0.0}

_ROLLER = {0: "unwind roller 0", 1: "master roller 1", 2: "roller 2", 3: "rewind/pull roller 3"}

_TENSION_BOUNDS = (10.0, 90.0)
_CHAMBER_BOUNDS = (25.0, 70.0)


def _input(name: str) -> Input:
    if name.startswith("dv"):
        i = int(name[2])
        return Input(name=name, unit="m/s", physical_range=(-0.5, 0.5),
                     description=f"{_ROLLER[i]} speed minus the line-speed reference")
    if name.startswith("v"):
        i = int(name[1])
        return Input(name=name, unit="m/s", physical_range=(-0.1, 1.0),
                     description=f"{_ROLLER[i]} surface speed")
    if name.startswith("u"):
        i = int(name[1])
        return Input(name=name, unit="N*m", physical_range=(-20.0, 20.0),
                     description=f"{_ROLLER[i]} motor torque (limits ±10 N*m)")
    if name.startswith("Gamma"):
        k = int(name[5])
        ctrl = k >= 2
        return Input(
            name=name, unit="degC", physical_range=(0.0, 150.0),
            description=f"chamber {k} temperature"
            + ("; a command moves the chamber set point (lag tau_c)" if ctrl else ""),
            controllable=ctrl,
            bounds=_CHAMBER_BOUNDS if ctrl else None,
            max_delta=25.0 if ctrl else None,
        )
    if name.endswith("_sp"):
        k = int(name[1])
        ctrl = k >= 2
        return Input(
            name=name, unit="N", physical_range=(0.0, 200.0),
            description=f"span {k} tension set point (tension PI of roller "
            f"{[0, 2, 3][k - 1]})",
            controllable=ctrl,
            bounds=_TENSION_BOUNDS if ctrl else None,
            max_delta=60.0 if ctrl else None,
        )
    raise ValueError(f"no schema entry for input {name!r}")


def _quality(name: str) -> Quality:
    k = int(name[1])
    if name.startswith("t"):
        return Quality(name=name, unit="N", physical_range=(-5.0, 300.0),
                       description=f"span {k} web tension", weight=0.0)
    tracks = k >= 2
    return Quality(
        name=name, unit="um", physical_range=(9.0e4, 1.1e5),
        description=f"pitch of a printed repeat in span {k} (l0 = 1e5 um unstretched)",
        target=QualityTarget(kind="track", quality="l1") if tracks else QualityTarget(),
        weight=1.0 if tracks else 0.0,
    )


_MAX_STEP = {"N": 20.0, "degC": 10.0}
"""largest change between consecutive products' commands (chamber set points: τ_c makes a
bigger step pointless within one product's pass)"""


def _setpoint_input(name: str, p: R2RParams) -> Input:
    k = int(name[5])
    return Input(name=name, unit="degC", physical_range=(0.0, 150.0),
                 description=f"chamber {k} temperature set point (the chamber follows with "
                 f"lag tau_c = {p.tau_chamber:g} s)", controllable=True,
                 bounds=_CHAMBER_BOUNDS, max_delta=25.0, lag_s=p.tau_chamber)


def _with_recipe(v: Input, nominal: dict[str, float]) -> Input:
    if not v.controllable:
        return v
    return v.model_copy(update={"nominal": round(nominal[v.name], 6),
                                "max_step": _MAX_STEP[v.unit]})


def r2r_schema(chamber_setpoints: bool = False, params: R2RParams | None = None) -> StageSchema:
    """The stage schema of the three-stage R2R printing line.  `chamber_setpoints`: the
    format-2 variant with the chamber set points as controllable inputs (see the module doc;
    nominals from `params`' registered operating point)."""
    if not chamber_setpoints:
        stages = [
            Stage(
                name=name,
                inputs=[_input(n) for n in STAGE_INPUTS[k]],
                qualities=[_quality(n) for n in STAGE_QUALITIES[k]],
            )
            for k, name in enumerate(("I", "II", "III"))
        ]
        return _schema(stages, 1)
    from koopline.simulator.steady_state import nominal_stage_values

    p = params or R2RParams()
    xs, _ = nominal_stage_values(p)
    stages = []
    for k, name in enumerate(("I", "II", "III")):
        measured = [_input(n).model_copy(update={"controllable": False, "bounds": None,
                                                 "max_delta": None})
                    if n.startswith("Gamma") else _input(n) for n in STAGE_INPUTS[k]]
        sps = [_setpoint_input(n, p) for n in STAGE_SETPOINTS[k]]
        recipe = {**xs[k], **{n: xs[k][n[:-3]] for n in STAGE_SETPOINTS[k]}}
        stages.append(Stage(name=name,
                            inputs=[_with_recipe(v, recipe) for v in [*measured, *sps]],
                            qualities=[_quality(n) for n in STAGE_QUALITIES[k]]))
    return _schema(stages, 2)


def _schema(stages: list[Stage], version: int) -> StageSchema:
    return StageSchema(
        format_version=version,
        line="r2r-3stage",
        description=(
            "Simulated roll-to-roll printing line (koopline simulator): four rollers, three "
            "spans with chambers; stage k is span k.  l2 and l3 track the same product's l1."
        ),
        stages=stages,
    )
