"""R2R plant simulator: independent physics, low-level control, scenarios, datasets, plots,
and the closed-loop client that drives the service over its API.

Never imports the model (``model_store`` beyond its stage schema) or the controller.

Public API (imported lazily, so ``import simulator`` stays cheap for the CLI):

- :class:`R2RPlant` (``simulator.r2r_plant``): one trial stepped in time, commands,
  product samples, recordings; :class:`StageSample`, :class:`PlantRecording`;
- :class:`R2RParams`, :class:`OperatingPoint` (``simulator.params``);
- :func:`steady_state`, :func:`nominal_operating_point`, :func:`nominal_stage_values`,
  :func:`registered_tensions`, :func:`pitch` (``simulator.steady_state``: the physics);
- :func:`r2r_schema`, :data:`COMMAND_CHANNEL` (``simulator.r2r_schema``);
- :class:`Scenario`, :class:`SetpointChange`, :func:`training_campaign`
  (``simulator.scenarios``); :func:`disturbance_test_trials`, :func:`run_scenarios`
  (``simulator.campaign``); :func:`load_dataset` (``simulator.dataset``).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "R2RPlant": "koopline.simulator.r2r_plant",
    "StageSample": "koopline.simulator.r2r_plant",
    "PlantRecording": "koopline.simulator.r2r_plant",
    "R2RParams": "koopline.simulator.params",
    "OperatingPoint": "koopline.simulator.params",
    "steady_state": "koopline.simulator.steady_state",
    "nominal_operating_point": "koopline.simulator.steady_state",
    "nominal_stage_values": "koopline.simulator.steady_state",
    "registered_tensions": "koopline.simulator.steady_state",
    "pitch": "koopline.simulator.steady_state",
    "r2r_schema": "koopline.simulator.r2r_schema",
    "COMMAND_CHANNEL": "koopline.simulator.r2r_schema",
    "Scenario": "koopline.simulator.scenarios",
    "SetpointChange": "koopline.simulator.scenarios",
    "training_campaign": "koopline.simulator.scenarios",
    "disturbance_test_trials": "koopline.simulator.campaign",
    "run_scenarios": "koopline.simulator.campaign",
    "load_dataset": "koopline.simulator.dataset",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'simulator' has no attribute {name!r}")
