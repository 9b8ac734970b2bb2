"""The results of the T1 / T2 sweeps: their rows, statistics, figures, Markdown tables and the papers' claims.

One concept a module: :mod:`.names` (envs, methods, settings, metrics), :mod:`.rows` (loading and selecting
the JSON rows), :mod:`.stats`, :mod:`.figures`, :mod:`.tables`, :mod:`.claims`, :mod:`.report` (every table
of one profile) and :mod:`.blocks` (the generated blocks of RESULTS.md). ``recipes/plot_results.py`` is
their Hydra app. The modules import each other relatively, so the package works both as ``recipes.results``
and as ``results`` (``python recipes/plot_results.py`` puts ``recipes/`` on ``sys.path``).
"""
