"""Accumulation of per-sample planning errors and flags into a protocol's tables, and the PlanningResult.

Every rule here is a card field (``accumulator``, ``prefix_mean``, ``l2_masked``, ``l2_convention``,
``col_convention``, ``col_convention_overrides``, ``report_steps``), reproduced in the reference's arithmetic
(float32 accumulators, per-sample Python-float means, float32 prefix means).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np
import pandas as pd
import torch

from ddeval.errors import InputError
from ddeval.metrics.planning_geometry import card_error
from ddeval.metrics.protocols import CONVENTIONS, PlanningProtocol
from ddeval.vocab import COMMANDS

_F32 = np.float32
#: Per-sample flags reported as rates (``per_step`` keys), in table order.
REPORT_KEYS = ("obj_col", "obj_box_col", "gt_col", "obj_box_col_plus", "obj_col_plus")
#: The columns of every planning figure (metrics.json, tables, intervals): the three horizons and their average.
COLUMNS = ("1s", "2s", "3s", "avg")


# ---------------------------------------------------------------------------------------- accumulators
def seq_sum_f32(values: np.ndarray) -> np.ndarray:
    """The references' float32 accumulator ``acc += value`` over samples, in order. (N, T) -> (T,) float32."""
    if values.dtype == np.float32:
        return np.cumsum(values, axis=0, dtype=np.float32)[-1] if len(values) else np.zeros(values.shape[1], _F32)
    acc = np.zeros(values.shape[1], dtype=_F32)
    for row in values:  # float64 value added into a float32 tensor: computed in float64, stored in float32
        acc = (acc.astype(np.float64) + row).astype(_F32)
    return acc


def rate_f32(total: np.ndarray, n: int) -> np.ndarray:
    """``accumulator / total`` as torch computes it (float32 / int64 -> float32), returned as float64."""
    return (torch.from_numpy(np.asarray(total, dtype=_F32)) / torch.tensor(n)).double().numpy()


def f32_mean_prefix(per_step: np.ndarray, k: int) -> float:
    """``tensor_float32[:k].mean()`` (ST-P3 / UniAD 'stp3' strategy)."""
    return float(torch.tensor(per_step[:k], dtype=torch.float32).mean())


def ade_up_to(err: np.ndarray, k: int) -> np.ndarray:
    """VAD / BEV-Planner ``compute_L2``: sum of the first k step errors in the traj dtype, / k. -> (N,) float64."""
    acc = np.zeros(len(err), dtype=err.dtype)
    for j in range(k):
        acc = (acc + err[:, j]).astype(err.dtype)
    return (acc / err.dtype.type(k)).astype(np.float64)


def seq_mean64(values: np.ndarray) -> float:
    """Python-float running sum over samples / count (``metric_dict[k] += ...; / num_valid``)."""
    return float(np.cumsum(values.astype(np.float64))[-1] / len(values)) if len(values) else float("nan")


def l2_errors(pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, card: PlanningProtocol) -> np.ndarray:
    """Per-step L2 (N, T) in the reference's arithmetic (masked sqrt where ``card.l2_masked``)."""
    sq = (pred - gt) ** 2
    if card.l2_masked:
        sq = sq * mask[..., None].to(sq.dtype if mask.dtype == torch.bool else mask.dtype)
    return torch.sqrt(sq.sum(dim=-1)).numpy()


# --------------------------------------------------------------------------------------------- tables
def convention_of(card: PlanningProtocol, key: str) -> str:
    """The published convention of one table row: ``l2_convention`` for L2, else the counter's override or
    ``col_convention``."""
    if key == "L2":
        return card.l2_convention
    return dict(card.col_convention_overrides).get(key, card.col_convention)


def _prefix(card: PlanningProtocol, vals: np.ndarray, k: int) -> float:
    """avg-up-to-t column from per-step values, in the card's ``prefix_mean`` arithmetic."""
    if card.prefix_mean == "float32":
        return f32_mean_prefix(vals, k)
    if card.prefix_mean == "float64":
        return float(np.array(vals[:k]).mean())
    raise card_error(card, "prefix_mean", '"float32" or "float64"')


def _per_step_column(card: PlanningProtocol, key: str, vals: np.ndarray, f: Optional[np.ndarray], k: int) -> float:
    """One native column (steps 1..k) from the per-step accumulators (``accumulator="float32_per_step"``)."""
    conv = convention_of(card, key)
    if conv == "at_t":
        return float(vals[k - 1])
    if conv == "any_up_to_t" and f is not None:
        return float(f[:, :k].any(1).mean())
    if conv in CONVENTIONS:
        return _prefix(card, vals, k)
    raise card_error(card, "col_convention" if key != "L2" else "l2_convention", f"one of {list(CONVENTIONS)}")


def _per_sample_column(card: PlanningProtocol, key: str, err: np.ndarray, f: Optional[np.ndarray], k: int
                       ) -> float:
    """One native column from each sample's own value up to step k, averaged (``accumulator="per_sample"``)."""
    conv = convention_of(card, key)
    if conv not in CONVENTIONS:
        raise card_error(card, "col_convention" if key != "L2" else "l2_convention", f"one of {list(CONVENTIONS)}")
    if key == "L2":
        return seq_mean64(err[:, k - 1].astype(np.float64) if conv == "at_t" else ade_up_to(err, k))
    if conv == "at_t":
        return seq_mean64(f[:, k - 1].astype(np.float64))
    if conv == "any_up_to_t":
        return seq_mean64(f[:, :k].any(1).astype(np.float64))
    return seq_mean64(torch.from_numpy(f[:, :k].astype(_F32)).mean(1).double().numpy())


def native_tables(card: PlanningProtocol, err: np.ndarray, flags: Dict[str, np.ndarray],
                  per_step: Dict[str, np.ndarray]) -> Dict[str, List[float]]:
    """The published table, computed along the reference's own route (per-sample means, float32 prefixes...)."""
    steps = card.report_steps
    out: Dict[str, List[float]] = {}
    if card.accumulator == "per_sample":
        out["L2"] = [_per_sample_column(card, "L2", err, None, k) for k in steps]
        for key, f in flags.items():
            out[key] = [_per_sample_column(card, key, err, f, k) for k in steps]
    elif card.accumulator == "float32_per_step":
        for key, vals in per_step.items():
            out[key] = [_per_step_column(card, key, vals, flags.get(key), k) for k in steps]
    else:
        raise card_error(card, "accumulator", '"float32_per_step" or "per_sample"')
    return {k: v + [float(sum(v) / len(v))] for k, v in out.items()}


def aggregate(card: PlanningProtocol, err: np.ndarray, flags: Dict[str, np.ndarray]
              ) -> Tuple[Dict[str, np.ndarray], Dict[str, List[float]]]:
    """Per-step accumulators and the native table over the evaluated samples."""
    n = len(err)
    report = {k: flags[k] for k in REPORT_KEYS if k in flags}
    if n == 0:
        nan = np.full(card.horizon, np.nan)
        per_step = {"L2": nan, **{k: nan for k in report}}
        return per_step, {k: [float("nan")] * 4 for k in per_step}
    if card.accumulator == "per_sample":
        per_step = {"L2": err.astype(np.float64).mean(0), **{k: v.mean(0) for k, v in report.items()}}
    else:
        per_step = {"L2": rate_f32(seq_sum_f32(err), n), **{k: rate_f32(v.sum(0), n) for k, v in report.items()}}
    native = native_tables(card, err, {k: v for k, v in report.items() if k != "gt_col"}, per_step)
    if "gt_col" in report:
        native["gt_col"] = native_tables(card, err, {"gt_col": report["gt_col"]},
                                         {"gt_col": per_step["gt_col"]})["gt_col"]
    return per_step, native


# --------------------------------------------------------------------------------------------- results
@dataclass
class PlanningResult:
    """L2 / collision result of one protocol.

    Attributes:
        protocol: the protocol card the numbers were computed under.
        num_samples: samples the protocol evaluated (after its skip rule); ``num_skipped`` the others.
        per_step: ``{"L2", "obj_col", "obj_box_col", "gt_col"[, "obj_box_col_plus"]}`` -> (T,) float64; rates are
            fractions (not %). Per-step values are the protocol's own accumulators (float32 where the reference is).
        per_sample: one row per input sample: ``index``, ``token``, ``evaluated``, ``skip_reason``, ``command``,
            ``L2_t``, ``col_t`` (predicted footprint/box hit), ``gt_col_t``, ``obj_box_col_t``, ``obj_col_t``.
        breakdown: native tables per command (right / left / straight) and per motion (moving / stationary).
    """

    protocol: PlanningProtocol
    num_samples: int
    num_skipped: int
    per_step: Dict[str, np.ndarray]
    per_sample: pd.DataFrame
    native: Dict[str, List[float]]
    flags: Dict[str, np.ndarray] = field(repr=False, default_factory=dict)
    breakdown: Dict[str, Dict[str, Any]] = field(default_factory=dict)

    def table(self, convention: Optional[str] = None) -> Dict[str, List[float]]:
        """``{"L2": [1s, 2s, 3s, avg], "obj_col": [...], "obj_box_col": [...], ...}``; avg = mean of 1/2/3 s.

        Args:
            convention: "avg_up_to_t", "at_t", "any_up_to_t" (fraction of samples with a hit at any step <= t;
                L2 stays avg-up-to-t) or None for the protocol's published convention (reference-exact numbers).
        """
        if convention is None:
            return {k: list(v) for k, v in self.native.items()}
        if convention not in CONVENTIONS:
            raise InputError("PlanningResult.table convention", f"one of {list(CONVENTIONS)} or None",
                             repr(convention))
        out: Dict[str, List[float]] = {}
        for key, vals in self.per_step.items():
            cols = []
            for step in self.protocol.report_steps:
                if convention == "at_t":
                    cols.append(float(vals[step - 1]))
                elif convention == "any_up_to_t" and key != "L2" and key in self.flags:
                    f = self.flags[key]
                    cols.append(float(f[:, :step].any(1).mean()) if len(f) else float("nan"))
                else:
                    cols.append(_prefix(self.protocol, vals, step))
            out[key] = cols + [float(np.mean(cols))]
        return out

    def to_dict(self) -> Dict[str, Any]:
        """JSON-serialisable summary including the protocol card."""
        return {
            "protocol": self.protocol.to_dict(),
            "num_samples": self.num_samples,
            "num_skipped": self.num_skipped,
            "per_step": {k: [float(x) for x in v] for k, v in self.per_step.items()},
            "table": self.table(),
            "tables": {c: self.table(c) for c in CONVENTIONS},
            "breakdown": self.breakdown,
            "units": {"L2": "m", "rates": "fraction"},
        }


def per_sample_frame(n: int, card: PlanningProtocol, keep: np.ndarray, err: np.ndarray,
                     flags: Dict[str, np.ndarray], tokens: Optional[Sequence[str]],
                     cmd: Optional[np.ndarray]) -> pd.DataFrame:
    """One row per input sample; skipped samples carry NaN metrics and their skip reason."""
    t = card.horizon
    data: Dict[str, Any] = {"index": np.arange(n), "token": list(tokens) if tokens is not None else [None] * n,
                            "evaluated": keep,
                            "skip_reason": np.where(keep, "", "incomplete_gt_mask").tolist()}
    if cmd is not None:
        data["command"] = np.asarray(COMMANDS, dtype=object)[cmd].tolist()
    for j in range(t):
        col = np.full(n, np.nan)
        col[keep] = err[:, j]
        data[f"L2_{j + 1}"] = col
    for key in ("col", "gt_col", "obj_box_col", "obj_col", "obj_box_col_plus", "obj_col_plus"):
        if key not in flags:
            continue
        for j in range(t):
            col = np.full(n, np.nan)
            col[keep] = flags[key][:, j]
            data[f"{key}_{j + 1}"] = col
    return pd.DataFrame(data)


def breakdown(card: PlanningProtocol, err: np.ndarray, flags: Dict[str, np.ndarray], gt: np.ndarray,
              cmd: Optional[np.ndarray], stationary_threshold: float) -> Dict[str, Dict[str, Any]]:
    """Native tables per command and per motion class (moving / stationary by GT displacement at T)."""
    groups: Dict[str, np.ndarray] = {}
    if cmd is not None:
        for i, name in enumerate(COMMANDS):
            groups[f"command={name}"] = cmd == i
    disp = np.linalg.norm(gt[:, -1], axis=-1) if len(gt) else np.zeros(0)
    groups["motion=moving"] = disp >= stationary_threshold
    groups["motion=stationary"] = disp < stationary_threshold
    out = {}
    for name, sel in groups.items():
        _, native = aggregate(card, err[sel], {k: v[sel] for k, v in flags.items()})
        out[name] = {"num_samples": int(sel.sum()), "table": native}
    return out
