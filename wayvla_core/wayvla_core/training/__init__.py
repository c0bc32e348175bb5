"""Training as config objects and a Python recipe.

- ``config``: ``TrainConfig`` (data spec, init spec, optimizer, augmentation, read-outs, trainable parts, schedule),
  frozen and checked when made; the `wayvla-train` flags that map onto it.
- ``recipes``: the named registry of stages (each naming its parent and its data by rule); ``stages`` runs one.
- ``data`` (datasets, frame pool, seeded batches), ``objectives`` (losses as ``(loss, metrics)``), ``model`` (init,
  pi0.5, LoRA, trainable parts), ``loop`` (the loop, save / resume, schedule, DDP), ``plots``.

The command line is ``wayvla_core.train`` (`wayvla-train`); `make policy` runs the registry
(``bringup_scripts/make_policy.py``).
"""
