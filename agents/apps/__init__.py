"""Applications over :mod:`agents.run`: the ``drp`` command line (``cli``), ``drp demo``
(``demo``), ``drp plot`` (``plotting``) and a stable-baselines3 features extractor (``sb3``).
"""
