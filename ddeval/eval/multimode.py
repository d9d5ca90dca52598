"""`ddeval score`'s multi-mode block: min-over-K L2 under each protocol and DiffusionDrive's mode diversity D.

Read from the predictions' ``candidates`` (per sample (K, T, 2), lidar frame; K may differ between samples and
models). Samples without candidates (or with K = 0) are skipped and counted (``num_without_candidates``); a file
where no scored sample has candidates gets no block at all, so its metrics.json and printed tables are unchanged.

min-over-K L2 (``min_over_k_l2``): per sample the oracle candidate is the one with the lowest ADE over the valid GT
steps (all 6, lidar frame, float64; ties: the lowest index; the same candidate under every protocol); that
trajectory is then scored as the plan by the protocol's own L2 definition (``ddeval.metrics.planning.evaluate_l2``:
its sample selection, frame, masking, accumulator and 1 / 2 / 3 s convention), so its columns read like the
protocol's L2 row. Diversity (``diversity``): the paper's Eq. 1 over every candidate of a sample
(``ddeval.metrics.diversity.mode_diversity``), averaged over the samples with candidates; protocol-independent.
"""
from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import pandas as pd

from ddeval.data.gt_cache import EGO_STEPS, GTCache
from ddeval.eval.predictions import Predictions
from ddeval.metrics.diversity import HALF_EGO_WIDTH, min_over_k_l2, mode_diversity
from ddeval.metrics.obstacles import history_keep, past_frames
from ddeval.metrics.planning import evaluate_l2
from ddeval.metrics.protocols import PlanningProtocol

SELECTION = "min_ade"
SELECTION_TEXT = ("per sample the candidate with the lowest ADE over the valid GT steps (6 steps, lidar frame; ties: "
                  "lowest index), scored by the protocol's own L2 definition")
DIVERSITY_NAME = "diffusiondrive_eq1"
DIVERSITY_TEXT = ("D = 1 - mean_i Area(tau_i ∩ U) / Area(tau_i ∪ U), U = union of all K candidates; a trajectory's "
                  "area = its polyline from the origin buffered by half the ego width; mean over samples")


def candidate_tokens(preds: Predictions, tokens: Sequence[str]) -> List[str]:
    """The ``tokens`` whose prediction has at least one candidate."""
    return [t for t in tokens if preds.results[t].candidates is not None and len(preds.results[t].candidates)]


def per_sample(preds: Predictions, cache: GTCache, tokens: Sequence[str]) -> pd.DataFrame:
    """One row per token with candidates: ``token``, ``K``, ``best_mode`` (min-ADE candidate), ``min_ade``, ``D``;
    samples are grouped by K so every group is computed at once."""
    rows = np.array([cache.index_of(t) for t in tokens], dtype=np.int64)
    ks = np.array([len(preds.results[t].candidates) for t in tokens], dtype=np.int64)
    best, ade, div = np.zeros(len(tokens), dtype=np.int64), np.zeros(len(tokens)), np.zeros(len(tokens))
    for k in np.unique(ks):
        sel = np.nonzero(ks == k)[0]
        cands = np.stack([preds.results[tokens[i]].candidates for i in sel])
        out = min_over_k_l2(cands, cache.arrays["ego_fut"][rows[sel]], cache.arrays["ego_fut_mask"][rows[sel]])
        best[sel], ade[sel], div[sel] = out["best_mode"], out["minADE"], mode_diversity(cands)
    return pd.DataFrame({"token": list(tokens), "K": ks, "best_mode": best, "min_ade": ade, "D": div})


def _protocol_min_l2(best_plans: np.ndarray, rows: np.ndarray, cache: GTCache, card: PlanningProtocol,
                     past: np.ndarray) -> Dict[str, Any]:
    """The card's L2 of the oracle candidates (after its scene-history rule, as ``score_planning``)."""
    keep = history_keep(card, past)
    r = rows[keep]
    l2e = cache.lidar2ego(r) if card.ego_frame else None
    res = evaluate_l2(best_plans[keep], cache.arrays["ego_fut"][r].astype(np.float32),
                      cache.arrays["ego_fut_mask"][r].astype(np.float32), card, lidar2ego=l2e)
    return {"convention": card.l2_convention, "table": res["table"], "per_step": [float(v) for v in res["per_step"]],
            "num_samples": res["num_samples"], "num_skipped": res["num_skipped"] + int((~keep).sum())}


def score_multimode(preds: Predictions, cache: GTCache, cards: Sequence[PlanningProtocol]
                    ) -> Optional[Dict[str, Any]]:
    """metrics.json's ``multimode`` block (see the module docstring), or None when no scored sample has candidates;
    ``per_sample`` (a DataFrame) is returned inside it for the CSV and removed before writing."""
    scored = [t for t in cache.tokens if t in preds.results]
    tokens = candidate_tokens(preds, scored)
    if not tokens:
        return None
    table = per_sample(preds, cache, tokens)
    rows = np.array([cache.index_of(t) for t in tokens], dtype=np.int64)
    best = np.stack([preds.results[t].candidates[m] for t, m in zip(tokens, table["best_mode"])])
    best = best.astype(np.float32).reshape(-1, EGO_STEPS, 2)
    past = past_frames(cache)[rows]
    k_values = sorted(int(k) for k in table["K"].unique())
    return {"K": k_values[0] if len(k_values) == 1 else None, "K_values": k_values,
            "num_samples": len(tokens), "num_without_candidates": len(scored) - len(tokens),
            "diversity": {"D": float(table["D"].mean()), "name": DIVERSITY_NAME, "definition": DIVERSITY_TEXT,
                          "radius_m": HALF_EGO_WIDTH, "num_samples": len(tokens)},
            "min_over_k_l2": {"selection": SELECTION, "definition": SELECTION_TEXT, "units": "m",
                              "protocols": {c.name: _protocol_min_l2(best, rows, cache, c, past) for c in cards}},
            "per_sample": table}


def format_multimode(block: Dict[str, Any]) -> str:
    """The printed summary: K, samples, D, then one min-over-K L2 row (1 / 2 / 3 s, avg) per protocol."""
    k = block["K"] if block["K"] is not None else f"{block['K_values'][0]}-{block['K_values'][-1]}"
    head = (f"multi-mode (K={k}; {block['num_samples']} samples with candidates, {block['num_without_candidates']} "
            f"without, skipped): diversity D {100 * block['diversity']['D']:.1f} % (DiffusionDrive Eq. 1, "
            f"buffer {block['diversity']['radius_m']:.3f} m)")
    lines = [head, "| min-over-K L2 (m), best candidate by ADE | samples | 1s | 2s | 3s | avg |", "|---" * 6 + "|"]
    for name, r in block["min_over_k_l2"]["protocols"].items():
        lines.append(f"| {name} ({r['convention']}) | {r['num_samples']} | "
                     + " | ".join("n/a" if not np.isfinite(v) else f"{v:.3f}" for v in r["table"]) + " |")
    return "\n".join(lines)
