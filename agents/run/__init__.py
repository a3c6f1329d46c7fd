"""The machinery that runs the model of :mod:`agents.model`: the Algorithm 2 loop and what it
needs around it.

``finetuner`` (``Finetuner``: the loop, which owns the run's state), ``driver`` (the training
environments, lines 7-9), ``policy`` (the actor's state between steps, a policy for one env),
``replay`` (the sequence replay), ``persistence`` (checkpoint files and the check of resume
arguments), ``setup`` (the parts of a new run: config, variant, weights), ``checks`` (the
checks made when a run is built), ``memory`` (the memory check of an update), ``evaluation``
(episodes, scores, videos). The loop imports the others; none of them imports the loop.
"""
