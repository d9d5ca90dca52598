"""The training and inference engine: ``ddeval train`` (iteration-based loop, resumable atomic checkpoints,
torch.distributed) and ``ddeval test`` (a model over a split -> predictions file).

Modules: :mod:`~ddeval.engine.train`, :mod:`~ddeval.engine.test`, :mod:`~ddeval.engine.checkpoint`,
:mod:`~ddeval.engine.optim`, :mod:`~ddeval.engine.distributed`, :mod:`~ddeval.engine.loaders`,
:mod:`~ddeval.engine.train_log`, :mod:`~ddeval.engine.cli`. Nothing is imported here, so ``import ddeval.engine``
stays light; see docs/training.md.
"""
