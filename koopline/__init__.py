"""koopline: feed-forward quality control for multistage manufacturing lines.

One distribution, one namespace.  Its areas are the repository's top-level folders, mapped
under this package when installed (``setup.py``):

- ``koopline.simulator``: the R2R plant (independent physics) and its API clients;
- ``koopline.model_store``: stage schema, SDK and baselines, training, bundles, registry;
- ``koopline.service``: what ``koopline serve`` runs (controller, state, HTTP and gRPC);
- ``koopline.bench``: benchmark and load tooling (imported by nothing else);
- ``koopline.cli``, ``koopline.demo``, ``koopline.serve_process``: the edges that may
  import every area.
"""

from __future__ import annotations

try:
    from importlib.metadata import PackageNotFoundError, version

    __version__ = version("koopline")
except PackageNotFoundError:  # pragma: no cover - running from a tree that is not installed
    __version__ = "0+unknown"

__all__ = ["__version__"]
