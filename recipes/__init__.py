"""The recipe scripts of c2l_rl: Hydra apps that run the library end to end.

Run a recipe as a script from the repository root, ``python recipes/c2l.py seed=1 methods=[bc,c2l_star]``,
or as a module, ``python -m recipes.c2l seed=1``. Each script imports its shared helpers (:mod:`recipes.utils`,
:mod:`recipes.sweep_cells` for the sweeps, the package :mod:`recipes.results` for ``plot_results``) relative to
its own package when it is imported as ``recipes.<name>`` and by plain name when it runs as a script (then
``recipes/`` is the first entry of ``sys.path``). Tests import them as ``from recipes import utils``.
"""
