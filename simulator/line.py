"""The R2R line's layout as the stages see it: which variables each stage measures.

Stage k is span k.  These names are the columns of every dataset, the keys of every
:class:`simulator.r2r_plant.StageSample` and the variables of the stage schema.
"""

from __future__ import annotations

__all__ = ["STAGE_INPUTS", "STAGE_QUALITIES", "STAGE_SETPOINTS"]

STAGE_INPUTS: tuple[tuple[str, ...], ...] = (
    ("v0", "u0", "v1", "dv1", "u1", "Gamma1", "t1_sp"),
    ("v2", "dv2", "u2", "Gamma2", "t2_sp"),
    ("v3", "dv3", "u3", "Gamma3", "t3_sp"),
)
"""measured inputs X_k of stages I, II, III (the paper's Table 2 plus each span's tension
set point): roller speeds [m/s], speed deviations from the line-speed reference [m/s],
motor torques [N*m], chamber temperatures [degC], tension set points [N]"""

STAGE_QUALITIES: tuple[tuple[str, ...], ...] = (("t1", "l1"), ("t2", "l2"), ("t3", "l3"))
"""quality indices Y_k: span tension [N] and pitch [um]"""

STAGE_SETPOINTS: tuple[tuple[str, ...], ...] = ((), ("Gamma2_sp",), ("Gamma3_sp",))
"""set points recorded per stage beside its measured inputs (dataset columns, stage samples):
the chamber temperature set points Γ_2_sp, Γ_3_sp [degC] that the measured Γ_2, Γ_3 follow
with lag τ_c.  Not in the default schema (the shipped bundles predate them); the schema
``r2r_schema(chamber_setpoints=True)`` makes them the controllable inputs."""
