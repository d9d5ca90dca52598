"""Controlled, seeded perception noise for the ground-truth-perception track (``data.perception_noise``).

Applied per frame to the GT boxes and polylines that :mod:`ddeval.data.gt_perception` hands the planner (lidar frame,
metres, radians, m/s). With every rate and deviation zero nothing is drawn and the inputs come back unchanged: the
clean track exactly.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, List, Tuple

import numpy as np

from ddeval.config import in_range, non_negative

#: Box columns of the GT boxes: [x, y, z, l, w, h, yaw, vx, vy].
POS, SIZE, YAW, VEL = slice(0, 2), slice(3, 6), 6, slice(7, 9)


@dataclass(frozen=True)
class PerceptionNoise:
    """How far the perception the planner sees is from the ground truth (all zero: the clean GT track).

    position_m: std of the x and the y of each box centre (each axis), metres.
    size_rel: std of the log of each box size (l, w, h), i.e. relative size noise (0.1 ~ 10 %).
    yaw_rad: std of each box heading, radians. velocity_mps: std of vx and vy (each), m/s.
    miss_rate: probability that a GT box is dropped (a miss), in [0, 1].
    false_positive_rate: expected false boxes per GT box of the frame (Poisson mean = rate x boxes before the
        misses); each copies the class, size and height of a random GT box, at a uniform position in the detection
        disc, uniform heading, zero velocity and no tracking id.
    map_point_m: std of each polyline point (each axis), metres. map_drop_rate: probability that a polyline is
        dropped, in [0, 1].
    seed: the noise seed; each frame draws from (seed, sample index, the sampler's sequence seed), so a run is
        reproducible and `ddeval test` (one fixed draw per sample) gives the same noise in any number of processes.
    """

    position_m: float = 0.0
    size_rel: float = 0.0
    yaw_rad: float = 0.0
    velocity_mps: float = 0.0
    miss_rate: float = 0.0
    false_positive_rate: float = 0.0
    map_point_m: float = 0.0
    map_drop_rate: float = 0.0
    seed: int = 0

    def validate(self) -> List[str]:
        """Out-of-range values ("field: expected ..., found ...")."""
        return (non_negative(self, "position_m", "size_rel", "yaw_rad", "velocity_mps", "false_positive_rate",
                             "map_point_m", "seed")
                + in_range(self, "miss_rate", 0.0, 1.0) + in_range(self, "map_drop_rate", 0.0, 1.0))

    @property
    def clean(self) -> bool:
        """True when nothing is perturbed (every field but the seed zero)."""
        return all(v == 0 for k, v in asdict(self).items() if k != "seed")

    @property
    def boxes_clean(self) -> bool:
        """True when the detections are not perturbed (the box fields zero)."""
        return not any((self.position_m, self.size_rel, self.yaw_rad, self.velocity_mps, self.miss_rate,
                        self.false_positive_rate))

    def to_dict(self) -> Dict[str, float]:
        return asdict(self)

    def summary(self) -> str:
        """One line of the non-zero settings, e.g. ``position 0.5 m, miss 0.2`` (``clean`` when none)."""
        names = {"position_m": "position {} m", "size_rel": "size {} (log)", "yaw_rad": "yaw {} rad",
                 "velocity_mps": "velocity {} m/s", "miss_rate": "miss {}", "false_positive_rate": "false pos. {}",
                 "map_point_m": "map points {} m", "map_drop_rate": "map drop {}"}
        parts = [text.format(getattr(self, k)) for k, text in names.items() if getattr(self, k)]
        return ", ".join(parts + ([f"seed {self.seed}"] if parts else [])) or "clean"


def noise_rng(noise: PerceptionNoise, index: int, sequence_seed: int) -> np.random.Generator:
    """The generator of one frame's noise: a pure function of (seed, sample index, sequence seed)."""
    return np.random.default_rng([int(noise.seed), int(index), int(sequence_seed) & ((1 << 63) - 1)])


def perturb_boxes(boxes: np.ndarray, labels: np.ndarray, ids: np.ndarray, noise: PerceptionNoise,
                  rng: np.random.Generator, range_m: float) -> Tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Noisy detections of one frame.

    Args: boxes (n, 9) [x, y, z, l, w, h, yaw, vx, vy] lidar frame; labels (n,) int64; ids (n,) int64 tracking ids;
        range_m: radius of the detection disc (where false boxes appear).
    Returns: boxes (m, 9) float64, labels (m,), ids (m,) (-1 for false boxes) and gt_index (m,) int64, the row of
        ``boxes`` each output comes from (-1 for false boxes); sorted by distance from the lidar, nearest first.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 9).copy()
    labels, ids = np.asarray(labels, np.int64).reshape(-1), np.asarray(ids, np.int64).reshape(-1)
    gt_index = np.arange(len(boxes), dtype=np.int64)
    if not noise.boxes_clean:
        boxes, labels, ids, gt_index = _noisy_boxes(boxes, labels, ids, noise, rng, range_m)
    order = np.argsort(np.hypot(boxes[:, 0], boxes[:, 1]), kind="stable")
    return boxes[order], labels[order], ids[order], gt_index[order]


def _noisy_boxes(boxes: np.ndarray, labels: np.ndarray, ids: np.ndarray, noise: PerceptionNoise,
                 rng: np.random.Generator, range_m: float) -> Tuple[np.ndarray, ...]:
    n = len(boxes)
    num_false = int(rng.poisson(noise.false_positive_rate * n)) if n and noise.false_positive_rate else 0
    keep = rng.random(n) >= noise.miss_rate
    out = boxes.copy()
    out[:, POS] += rng.normal(0.0, 1.0, (n, 2)) * noise.position_m
    out[:, SIZE] *= np.exp(rng.normal(0.0, 1.0, (n, 3)) * noise.size_rel)
    out[:, YAW] = _wrap(out[:, YAW] + rng.normal(0.0, 1.0, n) * noise.yaw_rad)
    out[:, VEL] += rng.normal(0.0, 1.0, (n, 2)) * noise.velocity_mps
    false = _false_boxes(boxes, labels, num_false, rng, range_m)
    return (np.concatenate([out[keep], false[0]]), np.concatenate([labels[keep], false[1]]),
            np.concatenate([ids[keep], np.full(num_false, -1, np.int64)]),
            np.concatenate([np.flatnonzero(keep).astype(np.int64), np.full(num_false, -1, np.int64)]))


def _false_boxes(boxes: np.ndarray, labels: np.ndarray, count: int, rng: np.random.Generator,
                 range_m: float) -> Tuple[np.ndarray, np.ndarray]:
    """``count`` false boxes (count, 9) and their labels: class, size and z of random GT boxes, uniform in the disc."""
    src = rng.integers(0, max(len(boxes), 1), count)
    radius, angle = range_m * np.sqrt(rng.random(count)), rng.uniform(-np.pi, np.pi, count)
    false = boxes[src].copy() if count else np.zeros((0, 9))
    false[:, 0], false[:, 1] = radius * np.cos(angle), radius * np.sin(angle)
    false[:, YAW] = rng.uniform(-np.pi, np.pi, count)
    false[:, VEL] = 0.0
    return false, labels[src] if count else np.zeros(0, np.int64)


def perturb_polylines(points: np.ndarray, labels: np.ndarray, noise: PerceptionNoise,
                      rng: np.random.Generator) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Noisy map of one frame: points (k, P, 2) lidar frame, labels (k,) -> kept points (m, P, 2) float32, labels
    (m,) and gt_index (m,) (row of the input), each point moved by N(0, map_point_m) per axis."""
    points = np.asarray(points, np.float32).copy()
    labels = np.asarray(labels, np.int64).reshape(-1)
    index = np.arange(len(points), dtype=np.int64)
    if noise.map_drop_rate == 0 and noise.map_point_m == 0:
        return points, labels, index
    keep = rng.random(len(points)) >= noise.map_drop_rate
    moved = points + (rng.normal(0.0, 1.0, points.shape) * noise.map_point_m).astype(np.float32)
    return moved[keep], labels[keep], index[keep]


def _wrap(yaw: np.ndarray) -> np.ndarray:
    return (yaw + np.pi) % (2 * np.pi) - np.pi
