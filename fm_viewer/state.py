"""The viewer's state and the logic on it, with no server and no browser in sight.

Everything here is plain Python + numpy so that it can be unit-tested directly:
playback (current frame, play/pause, step, speed, loop, the clock that advances only onto
frames that are ready), which frames to compute ahead, layer toggles and view settings,
live long-tail / misalignment thresholds, the metrics history that feeds the plot, bookmarks
(saved atomically to ``bookmarks.json``) and picking a point from a click ray.

The app (``fm_viewer.app``) owns one :class:`ViewerState` and guards it with a lock; the GUI
callbacks only mutate it, a render thread reads it.
"""

from __future__ import annotations

import collections
import datetime as _dt
import json
import math
import time
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Callable, Iterable, Literal, NamedTuple

import numpy as np

import fusionmapping as fm

# --------------------------------------------------------------------------- model choices

NO_MODEL = "no model"
"""Variant value meaning: show only the layers that need no network."""


ColorMode = Literal["fixed", "height", "range", "error"]
COLOR_MODES: tuple[str, ...] = ("fixed", "height", "range", "error")


class FrameKey(NamedTuple):
    """What one cached computation is: a frame through one variant, refined or not, under one
    what-if sensor setting (``fusionmapping.SensorConfig``; None: the sequence's own)."""

    index: int
    variant: str
    refine: bool
    sensor: "fm.SensorConfig | None" = None


# --------------------------------------------------------------------------- layers


@dataclass(frozen=True)
class LayerSpec:
    name: str
    """Node name under ``/world/ego`` (or ``/world`` for the trajectory)."""
    label: str
    """Checkbox label in the page."""
    default_visible: bool
    needs_model: bool = False


LAYERS: tuple[LayerSpec, ...] = (
    LayerSpec("camera", "Camera + image", True),
    LayerSpec("lidar", "LiDAR scan", False),
    LayerSpec("laser", "2D laser scan L_t", True),
    LayerSpec("mask", "3D-Mask boundaries", True),
    LayerSpec("pl_hat", "hat PL_t (preliminary)", True, needs_model=True),
    LayerSpec("pl_tilde", "tilde PL_t (refined)", True, needs_model=True),
    LayerSpec("long_tail", "Long-tail points (magenta)", True, needs_model=True),
    LayerSpec("misaligned", "Misaligned points (white)", True, needs_model=True),
    LayerSpec("pl_b", "B variant cloud (orange, A/B)", True, needs_model=True),
    LayerSpec("pl_prev", "Previous sensor setting's cloud (violet, What-if)", True, needs_model=True),
    LayerSpec("map", "Map_t (local map)", True),
    LayerSpec("trajectory", "Trajectory", True),
)
LAYER_NAMES: tuple[str, ...] = tuple(spec.name for spec in LAYERS)


# --------------------------------------------------------------------------- playback


@dataclass
class Playback:
    """Current frame and the playback controls.

    Playback never skips a frame and never shows one that is not computed yet: when the next
    frame is not ready the clock *stalls* (counted in ``stalls``) and advances as soon as it
    is, so a slow model slows playback down instead of making it jump.
    """

    num_frames: int
    frame: int = 0
    playing: bool = False
    speed: float = 1.0
    """Multiplier of ``base_fps``."""
    loop: bool = True
    base_fps: float = 10.0
    """Frames per second at speed 1 (KITTI records at 10 Hz)."""
    stalls: int = 0
    _next_due_s: float | None = field(default=None, repr=False)
    _advances: collections.deque = field(default_factory=lambda: collections.deque(maxlen=64), repr=False)

    def __post_init__(self) -> None:
        if self.num_frames < 1:
            raise ValueError(f"a sequence needs at least one frame, got {self.num_frames}")
        self.frame = self.clamp(self.frame)

    @property
    def interval_s(self) -> float:
        return 1.0 / max(1e-6, self.base_fps * self.speed)

    def clamp(self, index: int) -> int:
        return int(min(max(int(index), 0), self.num_frames - 1))

    def seek(self, index: int) -> int:
        self.frame = self.clamp(index)
        return self.frame

    def step(self, delta: int) -> int:
        """Move by ``delta`` frames; wraps around when looping, else stops at the ends."""
        target = self.frame + int(delta)
        if self.loop:
            target %= self.num_frames
        return self.seek(target)

    def next_frame(self) -> int | None:
        """The frame playback would show next, or None at the end without loop."""
        if self.frame + 1 < self.num_frames:
            return self.frame + 1
        return 0 if self.loop else None

    def play(self, now_s: float) -> None:
        if self.num_frames < 2:
            return
        if self.frame == self.num_frames - 1 and not self.loop:
            self.frame = 0  # play from the start, as media players do
        self.playing = True
        self._next_due_s = now_s + self.interval_s
        self._advances.clear()

    def pause(self) -> None:
        self.playing = False
        self._next_due_s = None

    def tick(self, now_s: float, ready: Callable[[int], bool]) -> int | None:
        """Advance playback if it is time and the next frame is ready; return the new frame."""
        if not self.playing:
            return None
        if self._next_due_s is None:
            self._next_due_s = now_s + self.interval_s
            return None
        if now_s < self._next_due_s:
            return None
        nxt = self.next_frame()
        if nxt is None:
            self.pause()
            return None
        if not ready(nxt):
            self.stalls += 1
            return None
        late_s = now_s - self._next_due_s
        # On time: keep the cadence exact. Late (after a stall): restart it from now,
        # rather than bursting through frames to catch up.
        self._next_due_s = self._next_due_s + self.interval_s if late_s < self.interval_s else now_s + self.interval_s
        self.frame = nxt
        self._advances.append(now_s)
        return nxt

    def seconds_to_next(self, now_s: float) -> float:
        """How long the playback thread may sleep before the next ``tick`` matters."""
        if not self.playing or self._next_due_s is None:
            return 0.05
        return max(0.0, min(0.05, self._next_due_s - now_s))

    def achieved_fps(self) -> float | None:
        """Frames per second over the recent advances (None with fewer than 3)."""
        if len(self._advances) < 3:
            return None
        span = self._advances[-1] - self._advances[0]
        return (len(self._advances) - 1) / span if span > 0 else None


def frames_ahead(playback: Playback, count: int) -> list[int]:
    """The current frame, then the next ``count`` frames playback will show, in order."""
    out = [playback.frame]
    i = playback.frame
    for _ in range(max(0, min(count, playback.num_frames - 1))):
        i += 1
        if i >= playback.num_frames:
            if not playback.loop:
                break
            i = 0
        out.append(i)
    return out


# --------------------------------------------------------------------------- diagnostics


def _diagnostics_default(name: str) -> float:
    return float(getattr(fm.DiagnosticsConfig(), name))


@dataclass
class Thresholds:
    """Live thresholds of the two labels (the paper's two problems).

    The definitions are ``fusionmapping.evaluation.diagnostics``'s (:func:`fusionmapping.label_errors`): a
    point is *erroneous* when its Map_t error exceeds ``max(error_abs_m, error_rel * range)``; an
    erroneous point is *long-tail* when its source pixel lies in the depth-discontinuity band
    (band score above ``band_rel_residual``) and *misaligned* when it does not. The defaults are
    ``fusionmapping.DiagnosticsConfig``'s, the pipeline's.
    """

    error_abs_m: float = field(default_factory=lambda: _diagnostics_default("error_abs_m"))
    error_rel: float = field(default_factory=lambda: _diagnostics_default("error_rel"))
    band_rel_residual: float = field(default_factory=lambda: _diagnostics_default("band_rel_residual"))

    @classmethod
    def from_config(cls, config: object) -> "Thresholds":
        """From a ``fusionmapping.DiagnosticsConfig`` (anything with the same field names)."""
        return cls(**{k: float(getattr(config, k)) for k in ("error_abs_m", "error_rel", "band_rel_residual")
                      if hasattr(config, k)})


def label_points(error_m: np.ndarray, range_m: np.ndarray, band_score: np.ndarray,
                 thresholds: Thresholds) -> tuple[np.ndarray, np.ndarray]:
    """(long_tail, misaligned) (N,) bool masks of points with (N,) ``error_m`` and ``range_m``
    (metres) and (N,) ``band_score`` at their pixels; points with NaN error are never labelled."""
    err = np.asarray(error_m, dtype=np.float32)
    rng = np.asarray(range_m, dtype=np.float32)
    score = np.asarray(band_score, dtype=np.float32)
    if not (err.shape == rng.shape == score.shape):
        raise ValueError(f"error_m {err.shape}, range_m {rng.shape} and band_score {score.shape} must match")
    return fm.label_errors(err, rng, score > thresholds.band_rel_residual, thresholds)


# --------------------------------------------------------------------------- metrics history

METRIC_NAMES: tuple[str, ...] = (
    "abs_rel", "rmse", "delta1", "emd_hat", "emd_tilde", "efs_hat", "efs_tilde", "num_long_tail", "num_misaligned",
)
METRIC_LABELS: dict[str, str] = {
    "abs_rel": "AbsRel", "rmse": "RMSE (m)", "delta1": "δ<1.25", "emd_hat": "EMD hat (m)",
    "emd_tilde": "EMD tilde (m)", "efs_hat": "EFS hat (m²)", "efs_tilde": "EFS tilde (m²)",
    "num_long_tail": "long-tail pts", "num_misaligned": "misaligned pts",
}


class MetricsHistory:
    """Per-frame metrics seen so far, per (variant, refine); feeds the plot along the sequence."""

    def __init__(self) -> None:
        self._data: dict[tuple[str, bool], dict[int, dict[str, float | None]]] = {}

    def record(self, key: FrameKey, metrics: dict[str, float | int | None]) -> None:
        self._data.setdefault((key.variant, key.refine), {})[int(key.index)] = dict(metrics)

    def get(self, key: FrameKey) -> dict[str, float | None] | None:
        return self._data.get((key.variant, key.refine), {}).get(int(key.index))

    def series(self, variant: str, refine: bool, metric: str) -> tuple[np.ndarray, np.ndarray]:
        """(frames, values) sorted by frame, float64, NaN where the metric is undefined."""
        rows = self._data.get((variant, refine), {})
        frames = np.array(sorted(rows), dtype=np.float64)
        values = np.array([_as_float(rows[int(f)].get(metric)) for f in frames], dtype=np.float64)
        return frames, values

    def aligned(self, metric: str, keys: Iterable[tuple[str, bool]]) -> tuple[np.ndarray, ...]:
        """Series of several (variant, refine) on the union of their frames, for one uplot."""
        keys = list(keys)
        frames = sorted({f for k in keys for f in self._data.get(k, {})})
        x = np.array(frames, dtype=np.float64)
        ys = []
        for k in keys:
            rows = self._data.get(k, {})
            ys.append(np.array([_as_float(rows[f].get(metric)) if f in rows else math.nan for f in frames]))
        return (x, *ys)

    def clear(self) -> None:
        self._data.clear()


def _as_float(v: object) -> float:
    if v is None:
        return math.nan
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


# --------------------------------------------------------------------------- bookmarks


@dataclass(frozen=True)
class Bookmark:
    frame: int
    note: str
    created: str
    """ISO-8601 local time the bookmark was made."""


class BookmarkStore:
    """Bookmarked frames with notes, one per frame, saved to a JSON file on every change.

    File format (``bookmarks.json``)::

        {"format": "fm-viewer-bookmarks/1", "sequence": "05",
         "bookmarks": [{"frame": 12, "note": "long tail on the car", "created": "..."}]}
    """

    FORMAT = "fm-viewer-bookmarks/1"

    def __init__(self, path: Path | None, sequence: str, num_frames: int) -> None:
        self.path = Path(path) if path is not None else None
        self.sequence = sequence
        self.num_frames = int(num_frames)
        self._items: dict[int, Bookmark] = {}

    @property
    def items(self) -> list[Bookmark]:
        return [self._items[f] for f in sorted(self._items)]

    def __len__(self) -> int:
        return len(self._items)

    def add(self, frame: int, note: str = "") -> Bookmark:
        frame = int(frame)
        if not 0 <= frame < self.num_frames:
            raise ValueError(f"frame {frame} is outside the sequence (0..{self.num_frames - 1})")
        bm = Bookmark(frame=frame, note=note.strip(), created=_dt.datetime.now().isoformat(timespec="seconds"))
        self._items[frame] = bm
        self.save()
        return bm

    def remove(self, frame: int) -> bool:
        removed = self._items.pop(int(frame), None) is not None
        if removed:
            self.save()
        return removed

    def get(self, frame: int) -> Bookmark | None:
        return self._items.get(int(frame))

    def neighbour(self, frame: int, direction: int) -> int | None:
        """The nearest bookmarked frame after (direction > 0) or before (< 0) ``frame``."""
        frames = sorted(self._items)
        if direction > 0:
            later = [f for f in frames if f > frame]
            return later[0] if later else None
        earlier = [f for f in frames if f < frame]
        return earlier[-1] if earlier else None

    def to_json(self) -> dict:
        return {
            "format": self.FORMAT,
            "sequence": self.sequence,
            "bookmarks": [{"frame": b.frame, "note": b.note, "created": b.created} for b in self.items],
        }

    def save(self) -> None:
        if self.path is not None:
            fm.atomic_write_json(self.path, self.to_json())

    def load(self) -> int:
        """Read the file if it exists; returns how many bookmarks were loaded.

        Raises ValueError naming the file when it is not a bookmarks file of this sequence.
        """
        if self.path is None or not self.path.exists():
            return 0
        try:
            obj = json.loads(self.path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{self.path}: not a readable bookmarks file ({e})") from e
        if not isinstance(obj, dict) or obj.get("format") != self.FORMAT or not isinstance(obj.get("bookmarks"), list):
            raise ValueError(f"{self.path}: not an fm-viewer bookmarks file (expected format {self.FORMAT!r})")
        if obj.get("sequence") != self.sequence:
            raise ValueError(f"{self.path}: bookmarks of sequence {obj.get('sequence')!r}, not {self.sequence!r}")
        items: dict[int, Bookmark] = {}
        for row in obj["bookmarks"]:
            try:
                frame = int(row["frame"])
                bm = Bookmark(frame=frame, note=str(row.get("note", "")), created=str(row.get("created", "")))
            except (KeyError, TypeError, ValueError) as e:
                raise ValueError(f"{self.path}: malformed bookmark entry {row!r}") from e
            if 0 <= frame < self.num_frames:
                items[frame] = bm
        self._items = items
        return len(items)


# --------------------------------------------------------------------------- picking


def pick_on_ray(
    origin: np.ndarray,
    direction: np.ndarray,
    points: np.ndarray,
    *,
    max_angle_rad: float = 0.015,
) -> int | None:
    """Index of the point a click ray selects, or None if no point is near the ray.

    Points within ``max_angle_rad`` of the ray (seen from its origin) are candidates; of those
    the one nearest the camera wins (what the user sees in front). Points behind the origin are
    ignored. ``origin``/``direction`` (3,) and ``points`` (N, 3) in the same frame.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return None
    o = np.asarray(origin, dtype=np.float64).reshape(3)
    d = np.asarray(direction, dtype=np.float64).reshape(3)
    norm = np.linalg.norm(d)
    if not np.isfinite(norm) or norm == 0:
        return None
    d = d / norm
    rel = pts - o
    t = rel @ d
    perp = np.linalg.norm(rel - t[:, None] * d, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        angle = np.where(t > 1e-6, np.arctan2(perp, t), np.inf)
    candidates = np.flatnonzero(angle <= max_angle_rad)
    if len(candidates) == 0:
        return None
    # Nearest along the ray, but ignore differences below 1 % of the distance so that a point
    # exactly on the ray beats one a hair closer yet visibly off it.
    t_c = t[candidates]
    front = candidates[t_c <= t_c.min() * 1.01 + 1e-6]
    return int(front[np.argmin(angle[front])])


@dataclass
class PickResult:
    """What a click picked: shown in the Inspect panel and marked in the 2D panels."""

    layer: str
    """Which cloud the point belongs to (``pl_hat``, ``pl_tilde``, ``pl_b``)."""
    frame: int
    point_velo: tuple[float, float, float]
    pixel_uv: tuple[int, int]
    depth_m: float
    """Predicted depth of the pixel."""
    error_m: float | None
    """Distance to Map_t (None without a map)."""
    label: str
    """``long-tail``, ``misaligned`` or ``ok``."""
    lidar_depth_m: float | None = None
    """Projected LiDAR depth at that pixel, where a LiDAR point lands on it."""
    gt_depth_m: float | None = None
    """Dense ground-truth depth (synthetic sequences)."""


# --------------------------------------------------------------------------- the whole state


@dataclass
class ViewerState:
    """Everything the page controls. The app mutates it under a lock; ``version`` counts changes."""

    playback: Playback
    variant: str = NO_MODEL
    refine: bool = True
    ab_mode: bool = False
    variant_b: str = "none"
    layers: dict[str, bool] = field(default_factory=lambda: {s.name: s.default_visible for s in LAYERS})
    color_mode: str = "error"
    point_size: float = 0.05
    max_points: int = 60_000
    """Cap on the points of one cloud sent to the browser."""
    follow: bool = True
    """Keep the car at the origin of the 3D view (the world moves)."""
    thresholds: Thresholds = field(default_factory=Thresholds)
    lookahead: int = 20
    """How many frames ahead of the current one the worker computes first."""
    prefetch_all: bool = False
    """After the look-ahead, keep computing the rest of the sequence (short sequences: the
    whole of it ends up cached and plays smoothly however slow the model is)."""
    pick: PickResult | None = None
    sensor: "fm.SensorConfig | None" = None
    """The what-if sensor setting frames are computed under (What-if tab; None: the sequence's own)."""
    sensor_prev: "fm.SensorConfig | None" = None
    """The setting before the last change: the What-if A/B shows it beside ``sensor``."""
    compare_sensor: bool = True
    """What-if A/B: compute and show the previous setting's result beside the new one."""
    version: int = 0

    def touch(self) -> int:
        self.version += 1
        return self.version

    @property
    def model_on(self) -> bool:
        return self.variant != NO_MODEL

    def key(self, index: int | None = None, *, variant: str | None = None,
            sensor: "fm.SensorConfig | None" = None) -> FrameKey:
        """The cache key of frame ``index`` (default: the current one) under ``variant`` and
        ``sensor`` (defaults: the state's)."""
        return FrameKey(self.playback.frame if index is None else int(index), variant or self.variant,
                        bool(self.refine), self.sensor if sensor is None else sensor)

    @property
    def comparing_sensor(self) -> bool:
        """The What-if A/B is on and has a previous setting to show."""
        return self.compare_sensor and self.sensor_prev is not None and self.sensor_prev != self.sensor

    def wanted_keys(self) -> list[FrameKey]:
        """What the worker should compute, most urgent first: the current frame (A, then B),
        then the frames playback will show next."""
        frames = frames_ahead(self.playback, self.lookahead)
        if self.prefetch_all:
            seen = set(frames)
            rest = frames_ahead(self.playback, self.playback.num_frames - 1)
            rest += list(range(self.playback.num_frames))  # without loop: the frames before the current one
            frames += [i for i in dict.fromkeys(rest) if i not in seen]
        variants = [self.variant] + ([self.variant_b] if self.ab_mode and self.variant_b != self.variant else [])
        out = []
        for i in frames:
            out += [self.key(i, variant=v) for v in variants]
            if self.comparing_sensor:
                out.append(self.key(i, sensor=self.sensor_prev))
        return out

    def layer_visible(self, name: str) -> bool:
        if name == "pl_b":
            return self.layers.get(name, False) and self.ab_mode and self.model_on
        if name == "pl_prev":
            return self.layers.get(name, False) and self.comparing_sensor and self.model_on
        if name == "pl_tilde" and not self.refine:
            return False
        return bool(self.layers.get(name, False))


def assign(obj: object, **values: object) -> None:
    """Set fields of the dataclass ``obj`` by keyword; a name that is not one of its fields raises
    TypeError (a GUI callback with a typo fails at once instead of adding an attribute)."""
    unknown = set(values) - {f.name for f in fields(obj)}
    if unknown:
        raise TypeError(f"{type(obj).__name__} has no field(s) {sorted(unknown)}")
    for name, value in values.items():
        setattr(obj, name, value)


def now_s() -> float:
    return time.monotonic()
