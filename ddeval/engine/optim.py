"""AdamW with a backbone learning-rate multiplier, linear warm-up + cosine schedule by iteration, gradient clipping.

The recipe is SparseDrive's (spec/model.md §1.6, §2.8), computed as mmcv computes it:

* parameter groups: every trainable parameter gets ``weight_decay``; those whose name starts with one of the
  model's ``backbone_prefixes`` (default ``("backbone.", "img_backbone.")``) get ``lr * backbone_lr_mult``;
* cosine annealing by iteration ``it`` (0-based, the iteration about to run) over ``total`` iterations to
  ``min_lr = min_lr_ratio * lr``: ``f_cos(it) = m + (1 - m) * (1 + cos(pi * it / total)) / 2``, ``m = min_lr_ratio``;
* linear warm-up over the first ``warmup_iters`` iterations, multiplying the cosine value (mmcv ``get_warmup_lr``):
  ``f(it) = f_cos(it) * (1 - (1 - it / warmup_iters) * (1 - warmup_ratio))`` for ``it < warmup_iters``;
* the lr of a group at iteration ``it`` is ``base_lr * group.lr_mult * f(it)``;
* gradient clipping by global L2 norm (``grad_clip <= 0`` measures the norm without clipping).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, Iterable, List, Mapping, Sequence, Tuple

import torch
from torch import nn

DEFAULT_BACKBONE_PREFIXES: Tuple[str, ...] = ("backbone.", "img_backbone.")


def backbone_prefixes(model: nn.Module) -> Tuple[str, ...]:
    """The parameter-name prefixes that get the backbone lr multiplier (model attribute ``backbone_prefixes``)."""
    declared = getattr(model, "backbone_prefixes", None)
    if declared is None:
        return DEFAULT_BACKBONE_PREFIXES
    if isinstance(declared, str):
        return (declared,)
    return tuple(declared)


def param_groups(model: nn.Module, weight_decay: float, backbone_lr_mult: float) -> List[Dict[str, Any]]:
    """AdamW parameter groups: ``[{"name": "backbone", ...}, {"name": "default", ...}]`` (empty groups dropped).

    Each group has ``params``, ``weight_decay``, ``lr_mult`` and ``param_names`` (for logs and tests). Frozen
    parameters (``requires_grad=False``) are left out.
    """
    prefixes = backbone_prefixes(model)
    named: Dict[str, List[Tuple[str, nn.Parameter]]] = {"backbone": [], "default": []}
    for name, p in model.named_parameters():
        if p.requires_grad:
            named["backbone" if name.startswith(prefixes) else "default"].append((name, p))
    mults = {"backbone": float(backbone_lr_mult), "default": 1.0}
    return [{"name": key, "params": [p for _, p in items], "param_names": [n for n, _ in items],
             "weight_decay": float(weight_decay), "lr_mult": mults[key]}
            for key, items in named.items() if items]


def build_optimizer(model: nn.Module, lr: float, weight_decay: float, backbone_lr_mult: float,
                    betas: Tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> torch.optim.AdamW:
    """AdamW over :func:`param_groups`; ``lr`` is the base lr (already scaled for the batch if asked)."""
    groups = param_groups(model, weight_decay, backbone_lr_mult)
    if not groups:
        raise ValueError(f"{type(model).__name__}: no trainable parameters, nothing to optimise")
    for g in groups:
        g["lr"] = lr * g["lr_mult"]
    return torch.optim.AdamW(groups, lr=lr, betas=betas, eps=eps, weight_decay=weight_decay)


@dataclass(frozen=True)
class Schedule:
    """Warm-up + cosine factor of the base lr, a pure function of the iteration (see the module docstring).

    Attributes:
        total: iterations of the run (the cosine reaches ``min_lr_ratio`` at ``it = total``).
        warmup_iters: length of the linear warm-up (0: none).
        warmup_ratio: factor at ``it = 0`` (mmcv ``warmup_ratio``, SparseDrive 1/3).
        min_lr_ratio: final factor of the cosine.
    """

    total: int
    warmup_iters: int = 0
    warmup_ratio: float = 1.0 / 3
    min_lr_ratio: float = 1e-3

    def cosine(self, it: int) -> float:
        """Cosine factor at iteration ``it`` (0-based), without warm-up."""
        progress = min(max(it, 0), self.total) / max(self.total, 1)
        m = self.min_lr_ratio
        return m + (1.0 - m) * (1.0 + math.cos(math.pi * progress)) / 2.0

    def factor(self, it: int) -> float:
        """lr / base_lr at iteration ``it`` (0-based)."""
        f = self.cosine(it)
        if self.warmup_iters > 0 and it < self.warmup_iters:
            f *= 1.0 - (1.0 - it / self.warmup_iters) * (1.0 - self.warmup_ratio)
        return f


class WarmupCosineLR:
    """Sets every group's lr to ``base_lr * lr_mult * schedule.factor(it)`` before iteration ``it``.

    Stateless apart from the base lr and the last iteration applied, so resuming is exact: ``state_dict`` /
    ``load_state_dict`` carry them and the schedule settings (checked on load).
    """

    def __init__(self, optimizer: torch.optim.Optimizer, base_lr: float, schedule: Schedule):
        self.optimizer = optimizer
        self.base_lr = float(base_lr)
        self.schedule = schedule
        self.last_iter = -1

    def lr_at(self, it: int, lr_mult: float = 1.0) -> float:
        """The lr of a group with multiplier ``lr_mult`` at iteration ``it``."""
        return self.base_lr * lr_mult * self.schedule.factor(it)

    def apply(self, it: int) -> List[float]:
        """Set the groups' lr for iteration ``it``; returns them."""
        for g in self.optimizer.param_groups:
            g["lr"] = self.lr_at(it, g.get("lr_mult", 1.0))
        self.last_iter = int(it)
        return [g["lr"] for g in self.optimizer.param_groups]

    def state_dict(self) -> Dict[str, Any]:
        s = self.schedule
        return {"base_lr": self.base_lr, "last_iter": self.last_iter, "total": s.total,
                "warmup_iters": s.warmup_iters, "warmup_ratio": s.warmup_ratio, "min_lr_ratio": s.min_lr_ratio}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.base_lr = float(state["base_lr"])
        self.last_iter = int(state["last_iter"])
        self.schedule = Schedule(int(state["total"]), int(state["warmup_iters"]), float(state["warmup_ratio"]),
                                 float(state["min_lr_ratio"]))


def clip_gradients(params: Iterable[torch.Tensor], max_norm: float) -> torch.Tensor:
    """Clip the global L2 norm of the gradients to ``max_norm`` (``<= 0``: no clipping); returns the norm before
    clipping (a 0-d tensor; inf / nan when a gradient is not finite: the caller must then skip the step)."""
    grads = [p for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    if max_norm > 0:
        return torch.nn.utils.clip_grad_norm_(grads, max_norm, error_if_nonfinite=False)
    return torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(p.grad.detach()) for p in grads]))


def trainable_parameters(optimizer: torch.optim.Optimizer) -> Sequence[torch.Tensor]:
    """The parameters the optimiser updates, in group order (the order gradients are reduced in)."""
    return [p for g in optimizer.param_groups for p in g["params"]]
