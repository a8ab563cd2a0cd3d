"""The plants and scenarios bundled with ccm_casadi.

Each ``NAME.toml`` here is a scenario (``python -m ccm_casadi.run NAME``) and
each plant ``*.py`` defines ``model = Model(...)``; they are read as files, by
path, not imported. In an installed package, ``reports/NAME/`` inside this
folder holds the trained pair (``weights.npz``, ``training_log.json``) and the
``verification.json`` committed with the repository's ``reports/NAME/``: a run
of a bundled scenario reuses them as a read-only cache.
"""
