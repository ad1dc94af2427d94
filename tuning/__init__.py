"""Gain tuning for auvjax controllers (imports auvjax; auvjax never imports it). docs/tuning.md.

Modules: ``config`` (the ``[tuning]`` section), ``params`` (bounded log-sigmoid parametrisation),
``sampling`` (seeded poses and perturbed vehicles), ``cost`` (the cost as a rollout monitor),
``optimize`` (per-member forward/reverse gradients, optax, early stopping, checkpoints),
``baseline`` (CMA-ES or random search at the same rollout budget), ``report`` (held-out tables
and figures), ``cli`` (``auvjax tune``).
"""
