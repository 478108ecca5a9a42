"""The offline side: stage schema, SDK model and baselines (torch), training, evaluation,
export of the mean path to CasADi, and the versioned bundle format and registry.

``schema``, ``mean_path`` and the bundle reader are torch-free; the service imports only those."""
