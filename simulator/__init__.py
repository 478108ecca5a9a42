"""R2R plant simulator: independent physics, low-level control, scenarios, datasets, plots,
and the closed-loop client that drives the service over its API.

Never imports the model (``model_store`` beyond its stage schema) or the controller."""
