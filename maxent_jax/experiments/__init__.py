"""Experiment scripts behind the ``maxent-jax`` subcommands.

Each module has a ``main(argv=None)`` that parses its options (``--help`` explains every one),
runs on embedded defaults and prints its results: ``sweep`` (hyperparameter sweeps), ``routes``,
``intersection`` and ``highway``. Modules are imported on demand by ``maxent_jax.cli``.
"""
