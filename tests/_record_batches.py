"""Run ``fusionmapping train-depth`` (argv after the script name) and record the batches each process
trains on: one JSON line per step in ``$FM_BATCH_LOG/rank<RANK>.jsonl``, the sha256 of every
sample's tensors (image, sources, 3D-Mask, LiDAR depth, prior, K, poses, index), in batch order.

Launched by tests/test_pack.py alone and under torchrun, to show that two processes see the batches
of one process with twice the batch. The batches are recorded as the DataLoader collates them
(before augmentation, which is seeded per rank)."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from dataclasses import fields
from pathlib import Path

import fusionmapping.train.depth as depth
from fusionmapping.train.datasets import collate_depth


def _digest(sample) -> str:
    h = hashlib.sha256()
    for f in fields(sample):
        value = getattr(sample, f.name)
        if value is not None:
            h.update(f.name.encode())
            h.update(value.contiguous().numpy().tobytes())
    return h.hexdigest()


def recording_collate(samples):
    log = Path(os.environ["FM_BATCH_LOG"]) / f"rank{os.environ.get('RANK', '0')}.jsonl"
    with open(log, "a") as f:
        f.write(json.dumps([_digest(s) for s in samples]) + "\n")
    return collate_depth(samples)


if __name__ == "__main__":
    depth.collate_depth = recording_collate      # _run_steps builds its DataLoader with this name
    sys.exit(depth.main(sys.argv[1:]))
