"""The training frame cache is bounded by bytes, not by frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fusionmapping.train.byte_cache import ByteLRU


def test_byte_lru_holds_at_most_its_budget_and_evicts_the_least_recently_used():
    cache = ByteLRU(100, size=len)
    for k in "abc":
        cache.put(k, b"x" * 40)              # the third does not fit beside the first two
    assert cache.nbytes == 80 and cache.get("a") is None and cache.get("b") is not None
    cache.put("d", b"x" * 40)                # b was used last: c goes
    assert cache.get("c") is None and cache.get("b") is not None and cache.nbytes == 80
    cache.put("big", b"x" * 101)             # larger than the whole budget: not kept, nothing evicted
    assert cache.get("big") is None and len(cache) == 2
    cache.put("b", b"x" * 10)                # replacing a value counts its new size only
    assert cache.nbytes == 50
    cache.resize(0)
    assert len(cache) == 0 and cache.nbytes == 0
    with pytest.raises(ValueError):
        ByteLRU(-1, size=len)


def test_the_dataset_cache_stays_within_its_bytes(synth_small):
    """Reading every sample through a DepthDataset whose budget is below what its frames take
    keeps at most the budget (an entry-count bound of 512 frames would keep them all)."""
    from fusionmapping.data import open_sequence
    from fusionmapping.train.datasets import DepthDataset

    root, seq_id = synth_small
    seq = open_sequence(root, seq_id)
    poses = np.tile(np.eye(4), (len(seq), 1, 1))
    poses[:, 0, 3] = np.arange(len(seq))              # 1 m apart: every target moves
    full = DepthDataset(seq, poses, height=64, width=192, with_lidar=True)
    for i in range(len(full)):
        full[i]
    one_target = full.cache.get(int(full.targets[0])).nbytes()
    assert one_target >= 64 * 192 * (3 + 4 + 4)       # image + 3D-Mask + LiDAR depth
    budget = int(1.5 * one_target)
    assert full.cache.nbytes > budget                 # what the frames take, all kept by the default budget
    ds = DepthDataset(seq, poses, height=64, width=192, with_lidar=True, cache_bytes=budget)
    for i in range(len(ds)):
        sample = ds[i]
        assert 0 < ds.cache.nbytes <= budget
        assert torch.equal(sample.image, full[i].image)


def test_the_sources_of_a_run_share_one_cache_budget(synth_small):
    """Two sources (a MixedDepthDataset) hold at most one budget between them, not one each."""
    from fusionmapping.data import open_sequence
    from fusionmapping.train.datasets import DepthDataset, MixedDepthDataset

    root, seq_id = synth_small
    seq = open_sequence(root, seq_id)
    poses = np.tile(np.eye(4), (len(seq), 1, 1))
    poses[:, 0, 3] = np.arange(len(seq))
    parts = [DepthDataset(seq, poses, height=64, width=192, cache_bytes=200_000) for _ in range(2)]
    mixed = MixedDepthDataset(parts)
    for i in range(len(mixed)):
        mixed[i]
        assert parts[0].cache.nbytes == parts[1].cache.nbytes <= 200_000
    assert parts[0].cache.get(int(parts[0].targets[-1])) is not parts[1].cache.get(int(parts[1].targets[-1]))


def test_steady_malloc_sets_glibc_unless_the_environment_does(monkeypatch):
    import sys

    from fusionmapping.train import memory

    if not sys.platform.startswith("linux"):
        assert memory.steady_malloc() is False
        return
    calls: list[tuple[int, int]] = []

    class FakeLibc:
        class mallopt:                       # records what steady_malloc asks glibc for
            argtypes = restype = None

            def __new__(cls, param, value):
                calls.append((param, value))
                return 1

    monkeypatch.setattr(memory.ctypes, "CDLL", lambda _name: FakeLibc)
    assert memory.steady_malloc() is True
    assert calls == [(memory.M_MMAP_THRESHOLD, 128 * 1024), (memory.M_ARENA_MAX, 2)]
    calls.clear()
    monkeypatch.setenv("MALLOC_ARENA_MAX", "8")
    assert memory.steady_malloc() is True and calls == [(memory.M_MMAP_THRESHOLD, 128 * 1024)]
    monkeypatch.undo()
    assert memory.steady_malloc() is True    # the real glibc takes them
