"""The training and inference engine: ``ddeval train`` (iteration-based loop, resumable atomic checkpoints,
torch.distributed), ``ddeval test`` (a model over a split -> predictions file) and ``ddeval cache-features``.

Modules, one job each: :mod:`~ddeval.engine.train` (the training loop), :mod:`~ddeval.engine.inference` (the one
inference loop: model from checkpoint, sharding, reset, seeding, the checked call), :mod:`~ddeval.engine.test`
(``ddeval test``: orchestration and the file's meta), :mod:`~ddeval.engine.features` (the feature cache and
planner-only training on it), :mod:`~ddeval.engine.seeding`, :mod:`~ddeval.engine.checkpoint`,
:mod:`~ddeval.engine.convert_checkpoint`, :mod:`~ddeval.engine.optim`, :mod:`~ddeval.engine.distributed`,
:mod:`~ddeval.engine.loaders`, :mod:`~ddeval.engine.train_log`, :mod:`~ddeval.engine.cli`. Nothing is imported here,
so ``import ddeval.engine`` stays light; see docs/training.md.
"""
