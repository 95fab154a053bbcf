"""Checkpoints: data, never code.

A checkpoint is one ``torch.save``d dict of plain values and tensors::

    {"format": "fusionmapping-checkpoint", "version": 1,
     "kind": "fusionmapping.depth",          # which model family it holds
     "model_config": {...},                  # enough to rebuild the model (plain JSON-like values)
     "model_state": {name: tensor},          # state_dict
     "step": 1234,                           # optimiser steps taken
     "optimizer_state": {...} | None,        # optimizer.state_dict(), for resuming
     "extra": {...}}                         # free-form plain values (metrics, run info)

It is written atomically (temporary sibling + rename, so a kill -9 leaves the old file or the
new one) and read with ``torch.load(weights_only=True)``, which refuses pickled code. Anything
that is not such a dict, or holds another ``kind``, raises :class:`CheckpointError` with the
path in the message.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from .errors import CheckpointError
from .io import atomic_write_bytes

CHECKPOINT_FORMAT = "fusionmapping-checkpoint"
CHECKPOINT_VERSION = 1


@dataclass
class Checkpoint:
    """A loaded checkpoint."""

    kind: str
    """Model family, e.g. ``fusionmapping.depth``."""
    model_config: dict[str, Any]
    """Plain-value config the model is rebuilt from."""
    model_state: dict[str, torch.Tensor]
    """The model's ``state_dict``."""
    step: int
    """Optimiser steps taken when it was written."""
    optimizer_state: dict[str, Any] | None = None
    """``optimizer.state_dict()``, or None for an inference-only checkpoint."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free-form plain values (run info, metrics)."""
    path: Path | None = None
    """Where it was read from."""


def save_checkpoint(path: str | Path, *, kind: str, model_config: dict[str, Any],
                    model_state: dict[str, torch.Tensor], step: int,
                    optimizer_state: dict[str, Any] | None = None,
                    extra: dict[str, Any] | None = None) -> Path:
    """Serialise a checkpoint and write it atomically to ``path``; returns the path.

    Tensors are moved to the CPU first, so a checkpoint written on a GPU loads anywhere.
    """
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "kind": str(kind),
        "model_config": _plain(model_config),
        "model_state": {k: v.detach().cpu() for k, v in model_state.items()},
        "step": int(step),
        "optimizer_state": _to_cpu(optimizer_state) if optimizer_state is not None else None,
        "extra": _plain(extra or {}),
    }
    buf = io.BytesIO()
    torch.save(payload, buf)
    path = Path(path)
    atomic_write_bytes(path, buf.getvalue())
    return path


def load_checkpoint(path: str | Path, *, kind: str | None = None,
                    map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Args:
        path: the ``.pt`` file.
        kind: if given, the checkpoint must hold this model family.
        map_location: where tensors are loaded (``torch.load``'s argument).

    Raises:
        CheckpointError: missing file, not a torch file, not a fusionmapping checkpoint, a
            newer format version, or a different ``kind``.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint file does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # noqa: BLE001 - unpickling errors come in many types
        raise CheckpointError(
            f"{path}: not a fusionmapping checkpoint (torch.load with weights_only=True failed: "
            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        what = type(payload).__name__ if not isinstance(payload, dict) else "a dict without the format marker"
        raise CheckpointError(f"{path}: not a fusionmapping checkpoint (found {what}; "
                              "a bare state_dict is not enough, it must carry its model config)")
    version = payload.get("version")
    if not isinstance(version, int) or version > CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {version!r} is newer than this "
                              f"fusionmapping understands ({CHECKPOINT_VERSION})")
    for key, typ in (("kind", str), ("model_config", dict), ("model_state", dict), ("step", int)):
        if not isinstance(payload.get(key), typ):
            raise CheckpointError(f"{path}: checkpoint field {key!r} is missing or not a {typ.__name__}")
    if kind is not None and payload["kind"] != kind:
        raise CheckpointError(f"{path}: holds a {payload['kind']!r} checkpoint, expected {kind!r}")
    return Checkpoint(
        kind=payload["kind"],
        model_config=payload["model_config"],
        model_state=payload["model_state"],
        step=payload["step"],
        optimizer_state=payload.get("optimizer_state"),
        extra=payload.get("extra") or {},
        path=path,
    )


def _plain(obj: Any) -> Any:
    """Configs as values ``weights_only`` loading accepts: dict/list/str/int/float/bool/None."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    try:
        import numpy as np

        if isinstance(obj, np.generic):
            return obj.item()
        if isinstance(obj, np.ndarray):
            return obj.tolist()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"checkpoint config value of type {type(obj).__name__} is not a plain value")


def _to_cpu(obj: Any) -> Any:
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def export_for_release(src: str | Path, dst: str | Path, *, dtype: torch.dtype = torch.float16,
                       inference: dict[str, Any] | None = None) -> Path:
    """Write a shippable copy of checkpoint ``src``: weights only, floating tensors as ``dtype``.

    Drops the optimizer state (two thirds of a training checkpoint's size with Adam) and stores
    weights in half precision; loading casts them back to the model's float32 parameters
    (``load_state_dict`` copies across dtypes), so predictions differ only by fp16 rounding.
    ``inference`` sets model-config fields that act at inference only (a depth network's
    ``confidence_offset``; loading the copy refuses a field its model does not know). The step,
    config and extra info are kept, plus ``extra["exported_from"]``.
    """
    ck = load_checkpoint(src)
    config = dict(ck.model_config) | dict(inference or {})
    state = {k: (v.to(dtype) if v.is_floating_point() else v) for k, v in ck.model_state.items()}
    extra = dict(ck.extra)
    extra["exported_from"] = str(Path(src).resolve())
    extra["stored_dtype"] = str(dtype).removeprefix("torch.")
    return save_checkpoint(dst, kind=ck.kind, model_config=config, model_state=state,
                           step=ck.step, optimizer_state=None, extra=extra)
