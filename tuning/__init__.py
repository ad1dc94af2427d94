"""Gain tuning for auvjax controllers (imports auvjax; auvjax never imports it). docs/tuning.md.

Modules: ``config`` (the ``[tuning]`` section), ``params`` (bounded log-sigmoid parametrisation),
``sampling`` (seeded poses and perturbed vehicles), ``cost`` (the cost as a rollout monitor),
``optimize`` (per-member forward/reverse gradients, optax, early stopping, checkpoints),
``baseline`` (CMA-ES or random search at the same rollout budget), ``report`` (held-out tables
and figures), ``worst`` (worst-case search), ``minmax`` (tuning against an adversarial pool of
starts), ``run`` (one tuning run from a config: its problem, then min-max or plain tuning),
``cli`` (``auvjax tune``), ``worst_cli`` (``auvjax worst``).
"""
