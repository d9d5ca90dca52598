"""Which samples `ddeval visualize` draws: one token, one scene, or the K a protocol scores worst.

The per-sample scores come from ``ddeval.eval.score.score_planning`` (the same per-sample frame `ddeval score`
writes to ``per_sample_<protocol>.csv``): L2 per step in metres (LIDAR_TOP frame), and per step the collision flags
of the protocol's reported counter (``card.reported_col_key``, e.g. ``obj_box_col``) and of the GT itself
(``gt_col``). Nothing here computes a metric.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, List, Optional

import numpy as np
import pandas as pd

from ddeval.data.gt_cache import EGO_STEPS, GTCache
from ddeval.errors import InputError
from ddeval.eval.predictions import Predictions
from ddeval.eval.score import score_planning, scored_tokens
from ddeval.metrics.planning import PROTOCOLS, PlanningResult
from ddeval.metrics.protocols import PlanningProtocol, get_protocol

RANK_KEYS = ("l2", "collision")


@dataclass(frozen=True)
class SampleScore:
    """One sample's scores under one protocol (None everywhere when the protocol skipped the sample).

    Attributes:
        l2: (6,) L2 per step, m; collides: (6,) bool, the protocol's reported counter per step;
        gt_collides: (6,) bool, the GT trajectory's own collision per step (``gt_col``) where the protocol has it;
        skip_reason: why the protocol did not evaluate the sample ("" when it did).
    """

    l2: Optional[np.ndarray]
    collides: Optional[np.ndarray]
    gt_collides: Optional[np.ndarray]
    skip_reason: str = ""

    @property
    def l2_avg(self) -> float:
        """Mean of the 6 per-step L2 errors (m), NaN when skipped."""
        return float(np.mean(self.l2)) if self.l2 is not None else float("nan")

    @property
    def collision_steps(self) -> int:
        """Number of steps the protocol counts as colliding (0 when skipped)."""
        return int(self.collides.sum()) if self.collides is not None else 0


def check_protocol(name: str) -> PlanningProtocol:
    """The card of ``--protocol NAME``, or a one-line error listing the known ones."""
    if name not in PROTOCOLS:
        raise InputError(f"--protocol {name}", f"one of {sorted(PROTOCOLS)}", "an unknown protocol",
                         "pick one of those (docs/conventions.md explains each)")
    return get_protocol(name)


def planning_scores(preds: Predictions, cache: GTCache, card: PlanningProtocol) -> PlanningResult:
    """The protocol's result over every scored sample (``ddeval score``'s own call)."""
    return score_planning(preds, cache, [card], scored_tokens(preds, cache))[card.name]


def _step_columns(row: pd.Series, key: str) -> Optional[np.ndarray]:
    """(6,) values of the per-sample columns ``KEY_1 .. KEY_6``, None when absent or NaN (skipped)."""
    cols = [f"{key}_{j}" for j in range(1, EGO_STEPS + 1)]
    if not all(c in row.index for c in cols):
        return None
    values = row[cols].to_numpy(dtype=np.float64)
    return None if np.isnan(values).any() else values


def sample_scores(result: PlanningResult) -> Dict[str, SampleScore]:
    """{token: :class:`SampleScore`} from the result's per-sample frame."""
    key = result.protocol.reported_col_key
    out = {}
    for _, row in result.per_sample.iterrows():
        l2 = _step_columns(row, "L2")
        col = _step_columns(row, key)
        gt = _step_columns(row, "gt_col")
        out[str(row["token"])] = SampleScore(l2, None if col is None else col != 0, None if gt is None else gt != 0,
                                             str(row["skip_reason"]))
    return out


def score_of(scores: Dict[str, SampleScore], token: str) -> SampleScore:
    """The token's scores; a sample the protocol dropped before evaluating (too few earlier keyframes in its scene,
    the card's ``min_past_frames``) gets an empty record saying so."""
    return scores.get(token) or SampleScore(None, None, None, "too few earlier keyframes (min_past_frames)")


def worst(scores: Dict[str, SampleScore], k: int, by: str) -> List[str]:
    """The ``k`` evaluated tokens ranked worst ``by`` "l2" (mean L2) or "collision" (colliding steps, then mean
    L2); ties keep cache order."""
    if by not in RANK_KEYS:
        raise InputError(f"--by {by}", f"one of {list(RANK_KEYS)}", "an unknown ranking")
    tokens = [t for t, s in scores.items() if s.l2 is not None]
    if by == "l2":
        key = [(-scores[t].l2_avg,) for t in tokens]
    else:
        key = [(-scores[t].collision_steps, -scores[t].l2_avg) for t in tokens]
    order = sorted(range(len(tokens)), key=lambda i: key[i])
    return [tokens[i] for i in order[:k]]


def best(scores: Dict[str, SampleScore], k: int) -> List[str]:
    """The ``k`` evaluated tokens ranked best: fewest colliding steps, then lowest mean L2 (the mirror of
    ``worst(by="collision")``); ties keep cache order."""
    tokens = [t for t, s in scores.items() if s.l2 is not None]
    return sorted(tokens, key=lambda t: (scores[t].collision_steps, scores[t].l2_avg))[:k]


def scene_tokens(cache: GTCache, preds: Predictions, scene: str) -> List[str]:
    """Tokens (timestamp order) of scene ``scene`` (name or token) that have a prediction; one-line error naming the
    scenes of the file otherwise."""
    names = cache.arrays["scene_name"].astype(str)
    tokens = cache.arrays["scene_token"].astype(str)
    rows = [i for i in range(len(cache)) if (names[i] == scene or tokens[i] == scene)
            and cache.tokens[i] in preds.results]
    if not rows:
        have = sorted({names[i] for i in range(len(cache)) if cache.tokens[i] in preds.results})
        raise InputError(f"--scene {scene}", f"a scene of the {cache.split} split with predictions",
                         "no such scene", f"choose one of {have[:6]}{' ...' if len(have) > 6 else ''}")
    return [cache.tokens[i] for i in rows]


def check_token(cache: GTCache, preds: Predictions, token: str) -> str:
    """``token`` when both the cache split and the predictions have it; one-line error otherwise."""
    if token not in set(cache.tokens):
        raise InputError(f"--token {token}", f"a sample token of the {cache.split} split of the GT cache",
                         "an unknown token", "check --split, or take a token from the predictions file")
    if token not in preds.results:
        raise InputError(f"--token {token}", "a token that the predictions file has", "none for it",
                         "pick a token the planner predicted")
    return token


def check_one_selection(token: Optional[str], scene: Optional[str], worst_k: Optional[int],
                        best_k: Optional[int]) -> None:
    """One-line error unless exactly one of the four selections is given."""
    given = [n for n, v in (("--token", token), ("--scene", scene), ("--worst", worst_k), ("--best", best_k))
             if v is not None]
    if len(given) != 1:
        raise InputError("the selection", "exactly one of --token, --scene, --worst K, --best K",
                         "none" if not given else " and ".join(given))


def select(cache: GTCache, preds: Predictions, scores: Dict[str, SampleScore], token: Optional[str] = None,
           scene: Optional[str] = None, worst_k: Optional[int] = None, best_k: Optional[int] = None,
           by: str = "l2") -> List[str]:
    """The tokens of the one selection given (``--token``, ``--scene``, ``--worst``, ``--best``)."""
    check_one_selection(token, scene, worst_k, best_k)
    if token is not None:
        return [check_token(cache, preds, token)]
    if scene is not None:
        return scene_tokens(cache, preds, scene)
    chosen = worst(scores, worst_k, by) if worst_k is not None else best(scores, best_k)
    if not chosen:
        raise InputError("the selection", "samples the protocol evaluated", "none",
                         "choose another --protocol (this one skipped every predicted sample)")
    return chosen

