"""Benchmark and load tooling (``koopline loadtest``, ``koopline controller bench``,
``koopline sim bench``), the compiled load generator and the canned floor servers.

Results go to ``bench/results/`` in the repository (or where ``--out`` says).  This package
may import every area; none of ``service``, ``model_store`` or ``simulator`` imports it.
"""
