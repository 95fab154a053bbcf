"""What both training commands (``train-depth``, ``train-refine``) share: where samples come from
(:class:`DataConfig`: sources, poses, the static-frame rule), the seeded sample walk that makes a
resumed run see the batches of an uninterrupted one, the distributed set-up (torchrun: nccl on GPUs,
gloo on CPUs) and the check that a resumed run has the configuration of the one it continues."""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import random
import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Callable, Literal

import numpy as np
import torch
import tyro

from ..errors import ConfigError
from .datasets import LaserSource

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DataConfig:
    """Where training frames and poses come from."""

    data_root: Path | None = None
    """Data root (KITTI odometry layout or a synthetic one); None: the bundled synthetic sequence."""
    sequence: str | None = None
    """Sequence id under the data root (``05``); required with ``--data-root``."""
    poses: Literal["odometry", "gt"] = "odometry"
    """Camera poses for the warp: LiDAR odometry (KISS-ICP, the paper's O_t) or ground truth."""
    laser: LaserSource = "extracted"
    """2D laser for the 3D-Mask: sliced from the Velodyne scan, or the native scan (synthetic only)."""
    max_frames: int | None = None
    """Use only the first N frames of the sequence (None: all)."""
    source: Annotated[tuple[str, ...], tyro.conf.UseAppendAction] = ()
    """Training sources ``ROOT:SEQ[:A:B][@W]`` (repeatable; see :mod:`fusionmapping.train.sources`),
    instead of ``--data-root/--sequence``: several sequences, roots and layouts at once."""
    sources_file: Path | None = None
    """A text file of sources, one ``ROOT:SEQ[:A:B][@W]`` per line (``#`` comments)."""
    min_motion_m: float = 0.05
    """Targets whose camera moved less than this (metres) towards a source frame stand still:
    out of the photometric loss (kept for the LiDAR term when it is on)."""

    def specs(self):
        """The :class:`~fusionmapping.train.sources.SourceSpec` list this config trains on."""
        from ..data.selection import SequenceArgs, resolve_sequence
        from .sources import SourceSpec, parse_source, read_sources_file

        listed = [parse_source(t) for t in self.source]
        if self.sources_file is not None:
            listed += read_sources_file(self.sources_file)
        if listed:
            if self.data_root is not None or self.sequence is not None or self.max_frames is not None:
                raise ConfigError("--source/--sources-file replace --data-root/--sequence/--max-frames; "
                                  "give one or the other")
            return listed
        # the one resolver of every command: $KITTI_ROOT, a root's only sequence, the bundled default
        root, seq_id = resolve_sequence(SequenceArgs(data_root=self.data_root, sequence=self.sequence))
        frames = f"0:{self.max_frames}" if self.max_frames is not None else None
        return [SourceSpec(root=root, sequence=seq_id, frames=frames)]


# -- distributed set-up ----------------------------------------------------------------------


@dataclass(frozen=True)
class Dist:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str) -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda asked for, but torch sees no GPU")
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    dev = torch.device(f"cuda:{local_rank}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group(backend="nccl" if use_cuda else "gloo")
    return Dist(rank=rank, world_size=world, local_rank=local_rank, device=dev)


def barrier(dist: Dist) -> None:
    if dist.enabled:
        torch.distributed.barrier()


# -- precision -------------------------------------------------------------------------------

Precision = Literal["float32", "bf16"]
"""Arithmetic of the networks' forward passes in training: ``float32``, or ``bf16`` (torch.autocast
to bfloat16 on the run's device: convolutions and matrix products in bf16, the weights, their
gradients and the optimiser state stay float32)."""


def autocast(device: torch.device, precision: Precision):
    """The context a network's forward pass runs in for ``precision`` (a no-op for ``float32``).

    Only the networks run under it: the losses take their outputs cast to float32, because
    bfloat16's 8-bit mantissa cannot hold the geometry (a pixel coordinate near 600 would move in
    steps of 4 pixels in the photometric warp, a point 40 m away in steps of 0.25 m)."""
    if precision == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ConfigError(f"--precision bf16: the GPU {torch.cuda.get_device_name(device)} has no bfloat16 support")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=precision == "bf16")


# -- data ------------------------------------------------------------------------------------


def open_training_sources(config: DataConfig, report: Callable[[str], None] = logger.info):
    """The opened :class:`~fusionmapping.train.sources.TrainingSource` of every source of ``config``."""
    from .sources import open_source

    opened = []
    for spec in config.specs():
        src = open_source(spec, config.poses)
        for why, count in src.left_out.items():
            report(f"source {spec}: {count} frames left out ({why})")
        opened.append(src)
    return opened


def camera_poses(sequence, source: Literal["odometry", "gt"]) -> np.ndarray:
    """(N, 4, 4) camera-2-to-world poses of ``sequence`` from odometry or ground truth."""
    if source == "gt":
        from ..data.types import ground_truth_poses

        poses_velo = ground_truth_poses(sequence, "use --poses odometry")   # one line naming why
        return np.asarray(poses_velo, dtype=np.float64) @ sequence.calib.T_velo_cam2
    from ..odometry.kiss import OdometryConfig, odometry_poses

    poses_velo, _ = odometry_poses(sequence, OdometryConfig())   # kiss-icp, or a bag's own tf odometry
    return poses_velo @ sequence.calib.T_velo_cam2


@functools.lru_cache(maxsize=8)
def _permutation(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(n)


@functools.lru_cache(maxsize=8)
def _weighted_draw(seed: int, epoch: int, probabilities: bytes) -> np.ndarray:
    p = np.frombuffer(probabilities, dtype=np.float64)
    return np.random.default_rng([seed, epoch, 1]).choice(len(p), size=len(p), p=p)


def batch_indices(step: int, rank: int, *, num_samples: int, batch_size: int, world_size: int,
                  seed: int, probabilities: np.ndarray | None = None) -> list[int]:
    """Sample indices of ``rank``'s batch at ``step``: a stateless walk through per-epoch
    permutations, so any step can be reproduced (resume) and ranks never overlap in a step.
    With ``probabilities`` (num_samples,), each epoch is instead ``num_samples`` seeded draws
    with those probabilities (the weighted mix of several training sources)."""
    start = (step * world_size + rank) * batch_size
    key = None if probabilities is None else np.ascontiguousarray(probabilities, dtype=np.float64).tobytes()
    out = []
    for p in range(start, start + batch_size):
        epoch, k = divmod(p, num_samples)
        order = _permutation(seed, epoch, num_samples) if key is None else _weighted_draw(seed, epoch, key)
        out.append(int(order[k]))
    return out


def step_decay_lr(lr: float, step: int, steps: int, *, decay_at: float = 0.75, factor: float = 0.1) -> float:
    """The learning rate of optimiser step ``step`` (0-based) of ``steps``: ``lr``, multiplied by
    ``factor`` from step ``decay_at * steps`` on (one step decay, as Monodepth2's schedule)."""
    return lr * (factor if step >= decay_at * steps else 1.0)


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def run_folder(run_dir: Path | None, default_name: str) -> Path:
    """A run's folder: ``run_dir``, or ``sessions/<default_name>`` when it is None."""
    return Path(run_dir) if run_dir is not None else Path("sessions") / default_name


def open_run(run_dir: Path | None, default_name: str, *, resume: bool, kind: str, config: Any,
             must_match: tuple[str, ...]) -> tuple[Path, Path, Any]:
    """``(run folder, its checkpoints/last.pt, the checkpoint to resume or None)``.

    ``run_dir`` None is ``sessions/<default_name>``. A run folder that already holds a checkpoint
    is continued only with ``resume`` (never overwritten), and only with a ``config`` that agrees
    with the saved one in ``must_match`` (:func:`check_resumable`); ``kind`` is the checkpoint
    kind the run writes."""
    from ..checkpoint import load_checkpoint

    run_dir = run_folder(run_dir, default_name)
    ckpt_path = run_dir / "checkpoints" / "last.pt"
    if not resume:
        if ckpt_path.exists():
            raise ConfigError(f"{ckpt_path}: the run folder already has a checkpoint; pass --resume to "
                              "continue it or choose another --run-dir")
        return run_dir, ckpt_path, None
    if not ckpt_path.is_file():
        raise ConfigError(f"{ckpt_path}: nothing to resume (no checkpoint); drop --resume to start a run")
    ckpt = load_checkpoint(ckpt_path, kind=kind)
    check_resumable(ckpt.extra.get("train_config"), config, must_match, ckpt_path)
    return run_dir, ckpt_path, ckpt


RECIPE_DIR = Path(__file__).resolve().parents[1] / "configs" / "recipe"
"""The shipped recipe as flag files (``common.args``, ``fused.args``, ``none.args``, ``refine.args``,
``export.args``): what ``scripts/train_weights.sh`` trains with and ``scripts/lodo.py`` validates."""


def read_recipe_args(path: Path) -> list[str]:
    """A recipe file's flags, as a command line would give them (``#`` comments, any layout)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: recipe file not found")
    return shlex.split(path.read_text(), comments=True)


RUN_CONFIG = "config.json"
"""File name, in a run folder, of the run's resolved configuration (what ``--resume`` starts from)."""


def parse_train_cli(cls: type, argv: list[str], prog: str, default_run_dir: Callable[[Any], Path]) -> Any:
    """The training config ``cls`` that ``argv`` asks for; with ``--resume``, every option the
    command line leaves out takes the value of the run's saved :data:`RUN_CONFIG`, so
    ``--run-dir R --resume`` alone continues the run as it was started.

    Options given with ``--resume`` keep their given value; those among the fields a run must
    share with the one it continues are then compared with the checkpoint's by
    :func:`open_run` (:func:`check_resumable`), which refuses a difference naming the field.
    ``default_run_dir(config)`` is the run folder used when ``--run-dir`` is left out. Repeatable
    options (tyro's append action, ``--source``) would add to a default rather than replace it:
    they start empty and take the saved value only when none is given."""
    flags = (tyro.conf.OmitArgPrefixes,)
    resume, run_dir = _resume_flags(argv)
    if not resume or "-h" in argv or "--help" in argv:
        return tyro.cli(cls, args=argv, prog=prog, config=flags)
    if run_dir is None:          # the default run folder is named after options (the variant)
        run_dir = default_run_dir(tyro.cli(cls, args=argv, prog=prog, config=flags))
    saved_path = run_dir / RUN_CONFIG
    if not saved_path.is_file():  # open_run says there is nothing to resume, or resumes from the checkpoint alone
        return tyro.cli(cls, args=argv, prog=prog, config=flags)
    try:
        saved = json.loads(saved_path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{saved_path}: cannot read the run's saved configuration ({e}); give every option "
                          "again or fix the file") from None
    base = config_from_json(cls, saved, where=saved_path, empty_appended=True)
    resumed = tyro.cli(cls, args=argv, prog=prog, config=flags, default=base)
    return _restore_appended(resumed, config_from_json(cls, saved, where=saved_path))


def _resume_flags(argv: list[str]) -> tuple[bool, Path | None]:
    """``(--resume given, --run-dir's value or None)`` read from ``argv`` before it is parsed: with
    ``--resume`` the options are parsed once, over the saved ones, so an option that is only valid
    beside saved ones (``--confidence-weight`` of a run with ``--prior confidence``) is accepted."""
    resume, run_dir = False, None
    for k, arg in enumerate(argv):
        if arg in ("--resume", "--no-resume"):
            resume = arg == "--resume"
        elif arg in ("--run-dir", "--run_dir") and k + 1 < len(argv):
            run_dir = Path(argv[k + 1])
        elif arg.startswith(("--run-dir=", "--run_dir=")):
            run_dir = Path(arg.split("=", 1)[1])
    return resume, run_dir


def config_from_json(cls: type, data: dict[str, Any], *, where: Path, empty_appended: bool = False) -> Any:
    """Rebuild the dataclass ``cls`` from its JSON form (:func:`jsonable` of ``asdict``): nested
    dataclasses, paths, tuples; keys ``cls`` lacks (a run folder's extras) are ignored, fields
    the JSON lacks keep their defaults. ``empty_appended``: repeatable fields start empty (see
    :func:`parse_train_cli`). A value of the wrong type is a :class:`ConfigError` naming ``where``."""
    import typing

    hints = typing.get_type_hints(cls, include_extras=True)
    kwargs: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.name not in data or not f.init:
            continue
        hint = hints[f.name]
        if empty_appended and _is_appended(hint):
            kwargs[f.name] = ()
            continue
        try:
            kwargs[f.name] = _from_json(hint, data[f.name], where, empty_appended)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"{where}: field {f.name!r}: {e}") from None
    return cls(**kwargs)


def _is_appended(hint: Any) -> bool:
    import typing

    return typing.get_origin(hint) is Annotated and tyro.conf.UseAppendAction in typing.get_args(hint)[1:]


def _from_json(hint: Any, value: Any, where: Path, empty_appended: bool) -> Any:
    import types
    import typing

    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Annotated:
        return _from_json(args[0], value, where, empty_appended)
    if value is None:
        return None
    if origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        return _from_json(options[0], value, where, empty_appended) if len(options) == 1 else value
    if dataclasses.is_dataclass(hint) and isinstance(hint, type):
        if not isinstance(value, dict):
            raise TypeError(f"expected an object for {hint.__name__}, got {value!r}")
        return config_from_json(hint, value, where=where, empty_appended=empty_appended)
    if hint is Path:
        return Path(value)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"expected a list, got {value!r}")
        elems = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else list(args)
        return tuple(_from_json(h, v, where, empty_appended) for h, v in zip(elems, value))
    return value


def _restore_appended(config: Any, saved: Any) -> Any:
    """``config`` with each repeatable field left empty on the command line set to ``saved``'s
    (recursively through nested dataclasses)."""
    import typing

    hints = typing.get_type_hints(type(config), include_extras=True)
    changes = {}
    for f in dataclasses.fields(config):
        value, old = getattr(config, f.name), getattr(saved, f.name)
        if _is_appended(hints[f.name]) and not value and old:
            changes[f.name] = old
        elif dataclasses.is_dataclass(value) and dataclasses.is_dataclass(old):
            restored = _restore_appended(value, old)
            if restored is not value:
                changes[f.name] = restored
    return dataclasses.replace(config, **changes) if changes else config


def check_resumable(saved: dict[str, Any] | None, config: Any, keys: tuple[str, ...], path: Path) -> None:
    """Refuse to resume the run whose saved config is ``saved`` with a ``config`` that differs in
    one of ``keys``. A sub-config option the saved run lacks (one added to the code after the run
    was written) counts as its default, so a run stays resumable when an option is added whose
    default is the old behaviour."""
    if not saved:
        return
    now = jsonable(dataclasses.asdict(config))
    diffs = []
    for k in keys:
        if k not in saved:
            continue
        old, value = saved[k], getattr(config, k)
        if isinstance(old, dict) and dataclasses.is_dataclass(value):
            old = {**_field_defaults(value), **old}
        if old != now[k]:
            diffs.append(f"{k}: checkpoint {saved[k]!r} != now {now[k]!r}")
    if diffs:
        raise ConfigError(f"{path}: cannot resume with a different configuration (" + "; ".join(diffs)
                          + "); --resume continues the run's saved options: drop the differing option (or give "
                          "the saved value), or use another --run-dir")


def _field_defaults(obj: Any) -> dict[str, Any]:
    """JSON form of the declared defaults of a dataclass's fields (fields without one left out)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        if f.default is not dataclasses.MISSING:
            v = f.default
        elif f.default_factory is not dataclasses.MISSING:
            v = f.default_factory()
        else:
            continue
        out[f.name] = dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v
    return jsonable(out)


def jsonable(obj: Any) -> Any:
    return json.loads(json.dumps(obj, default=str))


def replicas_in_sync(model: torch.nn.Module, dist: Dist) -> bool | None:
    """Under DDP, whether every process ended with the same weights (None: single process)."""
    if not dist.enabled:
        return None
    with torch.no_grad():
        digest = torch.stack([p.detach().double().sum() for p in model.parameters()]).cpu()
    gathered = [torch.zeros_like(digest) for _ in range(dist.world_size)]
    torch.distributed.all_gather(gathered, digest)
    return all(torch.equal(g, gathered[0]) for g in gathered)
