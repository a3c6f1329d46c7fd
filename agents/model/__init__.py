"""The model of Algorithm 2: what fine-tuning learns and how.

``config`` (FinetuneConfig, Table 5), ``variants`` (the baselines and ablations), ``world_model``
(the Action-Specific Dynamics Model over the fine-tuned pre-trained stack, Eq. 7-9, and the
filter of line 7), ``adapter`` (the Adapter), ``aggregation`` (a^agg over an episode's blocks),
``intrinsic`` (the APV/IPV bonus), ``behavior`` (lambda-returns, critic and actor, Eq. 10-12).
Nothing here steps an environment, writes a file or knows about a run: that is
:mod:`agents.run`.
"""
