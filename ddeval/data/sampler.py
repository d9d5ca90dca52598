"""Sample orders: the sequence-streaming training sampler and the contiguous-scene test order (spec/model.md §1.1).

Training (:class:`SequenceStreamSampler`): the temporal model keeps state (instance bank, instance queue) from one
iteration to the next, so every *batch slot* streams through one sequence frame by frame, in time order. A
sequence is a chunk of a scene (each scene is cut into ``split_num`` chunks of ``ceil(n / split_num)`` frames, the
reference's ``sequences_split_num=2``); see :func:`sequence_groups`.

How sequences reach slots (same idea as the reference's GroupInBatchSampler, with exact per-pass coverage): the
sequences are put in a stream made of successive *passes*, each pass a permutation of all sequences (seeded by
``(seed, pass)``; identity order without shuffle). There are ``world_size * batch_size`` global slots; at each
step, every slot whose sequence has ended takes the next sequence of the stream (slots in order). So

* within a slot, frames are consecutive frames of one sequence until it ends (``new_sequence`` marks the first
  frame of each sequence the slot starts: the model must reset that slot's temporal state there);
* every sample index appears exactly once per pass; a pass takes about ``len(dataset) / (world_size * batch_size)``
  steps (:attr:`steps_per_epoch`, the reference's ``num_iters_per_epoch``); slots cross pass boundaries freely;
* every rank simulates all global slots (cheap integer bookkeeping) and yields its own ``batch_size`` of them, so
  ranks never see the same sequence at the same time and need only agree on the seed;
* each sequence occurrence has its own augmentation seed (``aug_seed``): the dataset draws the image augmentation
  from it, so augmentation is constant along a sequence (``keep_consistent_seq_aug``) and reproducible.

The sampler is a *batch sampler* (``DataLoader(dataset, batch_sampler=sampler, collate_fn=collate)``); it yields
lists of :class:`SampleKey`. It is resumable: ``state_dict()`` gives the next step to yield. With DataLoader workers
prefetching, checkpoint the step of the last *consumed* batch instead (``batch['sampler_step'] + 1``, see
:meth:`SequenceStreamSampler.state_at`).

Testing (:class:`SceneSampler`): whole scenes, contiguous and in time order, batch 1; with several ranks each rank
gets a contiguous block of whole scenes (:func:`shard_scenes`), disjoint and together covering the dataset.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from typing import Any, Dict, Iterator, List, Mapping, NamedTuple, Optional, Sequence, Tuple

import numpy as np
from torch.utils.data import Sampler

from ddeval.errors import InputError


class SampleKey(NamedTuple):
    """What a training batch slot asks the dataset for.

    index: dataset index (infos sorted by timestamp). aug_seed: seed of the sequence occurrence (augmentation).
    new_sequence: first frame of a sequence in this slot. step: sampler step (iteration) of the batch.
    slot: global slot number. pass_index: which pass of the sequence stream this occurrence belongs to.
    """

    index: int
    aug_seed: int
    new_sequence: bool
    step: int = 0
    slot: int = 0
    pass_index: int = 0


def key_index(key: Any, scene_start: np.ndarray) -> Tuple[int, bool]:
    """(index, new_sequence) of a dataset key: a :class:`SampleKey` from the training sampler, or an int (test
    order: a new sequence at every scene start)."""
    if isinstance(key, SampleKey):
        return key.index, key.new_sequence
    index = int(key)
    return index, bool(scene_start[index])


def dist_info() -> Tuple[int, int]:
    """(rank, world_size) of the default torch.distributed group, (0, 1) when it is not initialised."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


# ----------------------------------------------------------------------------------------------------- grouping


def scene_starts(scene_tokens: Sequence[str], sweep_counts: Optional[Sequence[int]] = None) -> np.ndarray:
    """bool (N,): sample i starts a scene (infos sorted by timestamp). True at i = 0, where the scene token changes,
    and (as the reference decides) where the info has no lidar sweeps (first keyframe of a scene)."""
    n = len(scene_tokens)
    starts = np.zeros(n, dtype=bool)
    if n:
        starts[0] = True
        tokens = np.asarray(scene_tokens, dtype=object)
        starts[1:] = tokens[1:] != tokens[:-1]
        if sweep_counts is not None:
            starts |= np.asarray(sweep_counts).reshape(n) == 0
    return starts


def scene_ids(starts: np.ndarray) -> np.ndarray:
    """int64 (N,) scene number 0, 1, ... from the scene-start flags."""
    return np.cumsum(np.asarray(starts, dtype=np.int64)) - 1


def sequence_groups(scene_id: np.ndarray, split_num: int = 2) -> np.ndarray:
    """int64 (N,) sequence id: each scene of n frames is cut into chunks of ceil(n / split_num) consecutive frames
    (so up to ``split_num`` chunks; fewer for very short scenes). ``split_num=1``: one sequence per scene."""
    if split_num < 1:
        raise InputError("sequences split_num", "an integer >= 1", repr(split_num))
    scene_id = np.asarray(scene_id, dtype=np.int64)
    out = np.zeros(len(scene_id), dtype=np.int64)
    next_id = 0
    for s in np.unique(scene_id):
        idx = np.flatnonzero(scene_id == s)
        size = math.ceil(len(idx) / split_num)
        chunk = np.arange(len(idx)) // size
        out[idx] = next_id + chunk
        next_id += int(chunk[-1]) + 1
    return out


def _members(groups: np.ndarray) -> List[np.ndarray]:
    """Sample indices of each group id 0..G-1, in index (= time) order."""
    groups = np.asarray(groups, dtype=np.int64)
    order = np.argsort(groups, kind="stable")
    bounds = np.searchsorted(groups[order], np.arange(groups.max() + 2)) if len(groups) else np.zeros(1, int)
    return [order[bounds[g]:bounds[g + 1]] for g in range(len(bounds) - 1)]


# ----------------------------------------------------------------------------------------------------- training


@dataclass
class _Run:
    """One sequence occurrence assigned to a slot: frames members[group] at steps start .. start + len - 1."""

    start: int
    group: int
    pass_index: int
    position: int  # position of the group in its pass


class SequenceStreamSampler(Sampler):
    """Batch sampler streaming each batch slot through sequences (see the module docstring).

    Args:
        groups: int64 (N,) sequence id of every dataset index (:func:`sequence_groups`); ids 0..G-1, each
            sequence's frames in time order by index.
        batch_size: slots per rank.
        rank, world_size: this process and the number of processes (None -> torch.distributed, else 0 / 1).
        seed: same on every rank; drives the pass permutations and the augmentation seeds.
        shuffle: permute the sequences in every pass (False: pass order 0..G-1).
        steps_per_epoch: steps yielded by one ``iter()`` (None -> max(1, N // (world_size * batch_size))).
    """

    def __init__(self, groups: Sequence[int], batch_size: int = 1, rank: Optional[int] = None,
                 world_size: Optional[int] = None, seed: int = 0, shuffle: bool = True,
                 steps_per_epoch: Optional[int] = None):
        r, w = dist_info()
        self.rank = r if rank is None else int(rank)
        self.world_size = w if world_size is None else int(world_size)
        if batch_size < 1 or not 0 <= self.rank < self.world_size:
            raise InputError("sampler", "batch_size >= 1 and 0 <= rank < world_size",
                             f"batch_size={batch_size}, rank={self.rank}, world_size={self.world_size}")
        self.groups = np.asarray(groups, dtype=np.int64).reshape(-1)
        if len(self.groups) == 0:
            raise InputError("sampler", "at least one sample", "an empty dataset")
        self.members = _members(self.groups)
        if any(len(m) == 0 for m in self.members):
            raise InputError("sampler groups", "ids 0..G-1 with no gaps", f"unused ids in {np.unique(self.groups)}")
        self.lengths = np.array([len(m) for m in self.members], dtype=np.int64)
        self.batch_size = int(batch_size)
        self.num_slots = self.batch_size * self.world_size
        self.seed = int(seed)
        self.shuffle = bool(shuffle)
        self.steps_per_epoch = int(steps_per_epoch or max(1, len(self.groups) // self.num_slots))
        self._perms: Dict[int, np.ndarray] = {}
        self.step = 0
        self._reset()

    # -- the stream ------------------------------------------------------------------------------------------------

    def pass_order(self, pass_index: int) -> np.ndarray:
        """Sequence ids in the order pass ``pass_index`` hands them out."""
        if pass_index not in self._perms:
            g = len(self.members)
            if self.shuffle:
                rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, pass_index])))
                self._perms[pass_index] = rng.permutation(g)
            else:
                self._perms[pass_index] = np.arange(g)
            if len(self._perms) > 4:
                self._perms.pop(min(self._perms))
        return self._perms[pass_index]

    def aug_seed(self, pass_index: int, position: int) -> int:
        """Augmentation seed of the sequence at ``position`` of pass ``pass_index`` (63-bit int)."""
        ss = np.random.SeedSequence([self.seed, pass_index, position, 0x5EED])
        return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))

    def _reset(self) -> None:
        self._cursor = 0  # position in the infinite stream of (pass, position)
        self._heap: List[Tuple[int, int]] = [(0, s) for s in range(self.num_slots)]  # (free step, slot)
        self._runs: List[Optional[_Run]] = [None] * self.num_slots
        self._sim_step = 0

    def _advance_to(self, step: int) -> None:
        """Assign sequences to slots until every slot has a sequence covering ``step``."""
        if step < self._sim_step:
            self._reset()
        g = len(self.members)
        while self._heap[0][0] <= step:
            free, slot = heapq.heappop(self._heap)
            pass_index, position = divmod(self._cursor, g)
            group = int(self.pass_order(pass_index)[position])
            self._cursor += 1
            self._runs[slot] = _Run(free, group, pass_index, position)
            heapq.heappush(self._heap, (free + int(self.lengths[group]), slot))
        self._sim_step = step

    def keys_at(self, step: int, slots: Optional[Sequence[int]] = None) -> List[SampleKey]:
        """The keys of ``step`` for the given global slots (default: this rank's batch_size slots)."""
        self._advance_to(step)
        if slots is None:
            slots = range(self.rank * self.batch_size, (self.rank + 1) * self.batch_size)
        out = []
        for slot in slots:
            run = self._runs[slot]
            k = step - run.start
            out.append(SampleKey(int(self.members[run.group][k]), self.aug_seed(run.pass_index, run.position),
                                 k == 0, step, int(slot), run.pass_index))
        return out

    # -- torch Sampler protocol ------------------------------------------------------------------------------------

    def __iter__(self) -> Iterator[List[SampleKey]]:
        """Yield the batches from the current step to the end of its epoch (``steps_per_epoch`` steps per epoch)."""
        end = (self.step // self.steps_per_epoch + 1) * self.steps_per_epoch
        while self.step < end:
            keys = self.keys_at(self.step)
            self.step += 1
            yield keys

    def __len__(self) -> int:
        return self.steps_per_epoch

    @property
    def epoch(self) -> int:
        """Epoch of the next step."""
        return self.step // self.steps_per_epoch

    def set_epoch(self, epoch: int) -> None:
        """Jump to the first step of ``epoch`` (no-op if already inside it)."""
        if self.epoch != epoch:
            self.step = int(epoch) * self.steps_per_epoch

    def state_at(self, step: int) -> Dict[str, Any]:
        """A state that resumes at ``step`` (e.g. last consumed ``sampler_step`` + 1)."""
        return {"step": int(step), "seed": self.seed, "shuffle": self.shuffle, "num_slots": self.num_slots,
                "num_samples": int(len(self.groups)), "num_sequences": int(len(self.members)),
                "steps_per_epoch": self.steps_per_epoch}

    def state_dict(self) -> Dict[str, Any]:
        """The next step to yield and the settings it is only valid with."""
        return self.state_at(self.step)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Resume from :meth:`state_dict` / :meth:`state_at`; refuses a state made for other settings or data."""
        mine = self.state_at(0)
        for key in ("seed", "shuffle", "num_slots", "num_samples", "num_sequences"):
            if key in state and state[key] != mine[key]:
                raise InputError(f"sampler state {key!r}", repr(mine[key]), repr(state[key]),
                                 "resume with the same seed, batch size, world size and info file")
        self.step = int(state["step"])


# -------------------------------------------------------------------------------------------------------- testing


def shard_scenes(scene_id: np.ndarray, world_size: int) -> List[np.ndarray]:
    """Split indices into ``world_size`` contiguous blocks of whole scenes with about equal sample counts.

    Scene k (first index a, n samples) goes to rank floor((a + n / 2) * world_size / N). Blocks are disjoint,
    cover 0..N-1, keep time order; a rank may be empty when there are fewer scenes than ranks.
    """
    scene_id = np.asarray(scene_id, dtype=np.int64)
    n = len(scene_id)
    out: List[List[int]] = [[] for _ in range(world_size)]
    if n == 0:
        return [np.zeros(0, dtype=np.int64) for _ in range(world_size)]
    starts = np.flatnonzero(np.concatenate([[True], scene_id[1:] != scene_id[:-1]]))
    ends = np.concatenate([starts[1:], [n]])
    for a, b in zip(starts, ends):
        rank = min(world_size - 1, int((a + (b - a) / 2) * world_size // n))
        out[rank].extend(range(a, b))
    return [np.asarray(o, dtype=np.int64) for o in out]


class SceneSampler(Sampler):
    """Test-time order: this rank's block of whole scenes, contiguous and in time order (use with batch size 1).

    Args:
        scene_id: int64 (N,) scene number per index, non-decreasing blocks (:func:`scene_ids` on sorted infos).
        rank, world_size: None -> torch.distributed, else 0 / 1.
    """

    def __init__(self, scene_id: Sequence[int], rank: Optional[int] = None, world_size: Optional[int] = None):
        r, w = dist_info()
        self.rank = r if rank is None else int(rank)
        self.world_size = w if world_size is None else int(world_size)
        self.scene_id = np.asarray(scene_id, dtype=np.int64)
        self.indices = shard_scenes(self.scene_id, self.world_size)[self.rank]

    def new_sequence(self) -> np.ndarray:
        """bool per yielded index: the first frame of a scene (the model resets its temporal state there)."""
        s = self.scene_id[self.indices]
        return np.concatenate([[True], s[1:] != s[:-1]]) if len(s) else np.zeros(0, dtype=bool)

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices.tolist())

    def __len__(self) -> int:
        return len(self.indices)
