"""The sequence-streaming training sampler and the contiguous-scene test order (ddeval.data.sampler)."""
from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from ddeval.data.sampler import (SceneSampler, SequenceStreamSampler, scene_ids, scene_starts, sequence_groups,
                                 shard_scenes)
from ddeval.errors import InputError

#: 7 scenes of varied length, infos sorted by time (scene blocks are contiguous).
SCENE_LENGTHS = [10, 7, 1, 12, 9, 4, 16]


def _scenes():
    tokens = [f"scene{k}" for k, n in enumerate(SCENE_LENGTHS) for _ in range(n)]
    return tokens, scene_ids(scene_starts(tokens))


def test_scene_starts_and_sequence_chunks():
    tokens, sid = _scenes()
    assert sid.tolist()[:11] == [0] * 10 + [1]
    groups = sequence_groups(sid, 2)
    sizes = np.bincount(groups).tolist()
    assert sizes == [5, 5, 4, 3, 1, 6, 6, 5, 4, 2, 2, 8, 8]  # ceil(n / 2)-frame chunks
    assert np.all(np.diff(groups) >= 0)
    assert sequence_groups(sid, 1).tolist() == sid.tolist()
    # the reference also starts a sequence where an info has no sweeps
    starts = scene_starts(["a", "a", "a"], [0, 3, 0])
    assert starts.tolist() == [True, False, True]


def _collect(sampler, steps):
    it = iter(())
    out = []
    while len(out) < steps:
        try:
            out.append(next(it))
        except StopIteration:
            it = iter(sampler)
    return out


def test_stream_covers_each_index_once_per_pass_with_continuous_slots():
    _, sid = _scenes()
    groups = sequence_groups(sid, 2)
    n = len(groups)
    s = SequenceStreamSampler(groups, batch_size=3, rank=0, world_size=1, seed=7)
    assert len(s) == n // 3
    batches = _collect(s, 120)
    assert all(len(b) == 3 for b in batches)
    keys = [k for b in batches for k in b]
    for p in (0, 1, 2):
        assert Counter(k.index for k in keys if k.pass_index == p) == Counter(range(n)), p
    for slot in range(3):
        seq = [k for k in keys if k.slot == slot]
        assert [k.step for k in seq] == list(range(120))
        assert seq[0].new_sequence
        for a, b in zip(seq, seq[1:]):
            if b.new_sequence:
                assert a.index == np.flatnonzero(groups == groups[a.index])[-1]  # previous sequence finished
            else:  # the next frame of the same sequence, same augmentation
                assert (b.index, groups[b.index], b.aug_seed) == (a.index + 1, groups[a.index], a.aug_seed)
                assert b.pass_index == a.pass_index
        starts = [k.index for k in seq if k.new_sequence]
        assert all(i == 0 or groups[i] != groups[i - 1] for i in starts)


def test_stream_is_seeded_and_passes_are_shuffled():
    groups = sequence_groups(_scenes()[1], 2)
    a = SequenceStreamSampler(groups, 2, 0, 1, seed=1)
    b = SequenceStreamSampler(groups, 2, 0, 1, seed=1)
    c = SequenceStreamSampler(groups, 2, 0, 1, seed=2)
    ka, kb, kc = (_collect(x, 40) for x in (a, b, c))
    assert ka == kb and ka != kc
    assert not np.array_equal(a.pass_order(0), a.pass_order(1))
    plain = SequenceStreamSampler(groups, 1, 0, 1, shuffle=False)
    assert [k[0].index for k in _collect(plain, len(groups))] == list(range(len(groups)))


def test_ranks_partition_the_global_slots():
    groups = sequence_groups(_scenes()[1], 2)
    world = [SequenceStreamSampler(groups, 2, r, 3, seed=5) for r in range(3)]
    single = SequenceStreamSampler(groups, 6, 0, 1, seed=5)  # same 6 global slots, all on one rank
    assert world[0].steps_per_epoch == single.steps_per_epoch == len(groups) // 6
    per_rank = [_collect(w, 30) for w in world]
    glob = _collect(single, 30)
    for t in range(30):
        merged = [k for r in range(3) for k in per_rank[r][t]]
        assert merged == glob[t]
        assert [k.slot for k in merged] == list(range(6))


def test_resume_from_a_state_continues_identically():
    groups = sequence_groups(_scenes()[1], 2)
    ref = SequenceStreamSampler(groups, 2, 0, 1, seed=3)
    full = _collect(ref, 50)
    first = SequenceStreamSampler(groups, 2, 0, 1, seed=3)
    head = _collect(first, 17)
    state = first.state_dict()
    assert state["step"] == 17
    resumed = SequenceStreamSampler(groups, 2, 0, 1, seed=3)
    resumed.load_state_dict(state)
    assert resumed.epoch == 17 // resumed.steps_per_epoch
    tail = _collect(resumed, 33)
    assert head + tail == full
    # keys_at is random access; also after going back in time
    assert resumed.keys_at(3) == full[3]
    with pytest.raises(InputError, match="seed"):
        SequenceStreamSampler(groups, 2, 0, 1, seed=4).load_state_dict(state)
    with pytest.raises(InputError, match="num_slots"):
        SequenceStreamSampler(groups, 3, 0, 1, seed=3).load_state_dict(state)


def test_epochs_have_steps_per_epoch_batches():
    groups = sequence_groups(_scenes()[1], 2)
    s = SequenceStreamSampler(groups, 2, 0, 1, seed=0)
    e0, e1 = list(s), list(s)
    assert len(e0) == len(e1) == len(s) == len(groups) // 2
    assert e0[-1][0].step + 1 == e1[0][0].step
    s.set_epoch(5)
    assert next(iter(s))[0].step == 5 * len(s)


def test_test_order_is_contiguous_time_sorted_and_sharded():
    _, sid = _scenes()
    n = len(sid)
    assert list(SceneSampler(sid, 0, 1)) == list(range(n))
    for world in (1, 2, 3, 4, 7, 9):
        shards = shard_scenes(sid, world)
        allidx = np.concatenate(shards)
        assert sorted(allidx.tolist()) == list(range(n)) and len(allidx) == n  # disjoint and covering
        for r, sh in enumerate(shards):
            assert np.all(np.diff(sh) == 1)  # contiguous, time order
            sampler = SceneSampler(sid, r, world)
            assert list(sampler) == sh.tolist()
            if len(sh):
                # whole scenes only
                scenes = np.unique(sid[sh])
                assert sum(SCENE_LENGTHS[s] for s in scenes) == len(sh)
                np.testing.assert_array_equal(sampler.new_sequence(), scene_starts([str(x) for x in sid[sh]]))
    sizes = [len(s) for s in shard_scenes(sid, 2)]
    assert abs(sizes[0] - sizes[1]) <= max(SCENE_LENGTHS)
