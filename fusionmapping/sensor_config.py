"""The sensor config file: a platform's what-if sensor settings, and the one rule that applies them.

A user mounting a planar scanner on their own robot asks "what if the laser sat at 0.4 m, or the
3D-Mask reached higher?". The answer is five numbers, saved as a small JSON file::

    {"format": "fusionmapping-sensor-config/1", "sequence": "00",
     "laser_height_m": 0.4, "mask_below_m": 0.4, "mask_above_m": 1.2,
     "map_num_scans": 5, "stride": 4}

Each field replaces one field of the pipeline's configs (:data:`FIELDS`):

=================  ======================================  =========================================
field              replaces                                paper
=================  ======================================  =========================================
laser_height_m     ``LaserConfig.laser_height_m`` (m)      the laser plane, 1.2 m above the ground
mask_below_m       ``MaskConfig.below_m`` (m)              Eq. 4, L_l: the scan shifted down
mask_above_m       ``MaskConfig.above_m`` (m)              Eq. 5, L_u: the scan shifted up
map_num_scans      ``LocalMapConfig.num_scans``            Eq. 3, Map_t from the latest scans
stride             ``PipelineConfig.stride`` (pixels)      hat PL_t: every stride-th pixel in u, v
=================  ======================================  =========================================

A field left out keeps the command's value (the platform's defaults: :func:`laser_config_for`
for the laser plane, the config defaults for the rest). ``format`` and ``sequence`` are optional;
``sequence`` says which sequence the file was saved from and is not checked (one platform, many
sequences). The laser height applies to scans *sliced* out of a 3D scan; a native planar scan
(``laser_source="native"``) is where its scanner put it.

``fm-viewer`` saves the file from its What-if tab (by default ``sessions/sensors/<sequence>.json``
under the working folder, loaded on open when it exists); ``fm-viewer record``, ``fusionmapping
eval`` and ``fusionmapping figures`` take it with ``--sensor-config FILE``. Every one of them turns
it into configs through :meth:`SensorConfig.apply`, the only copy of that rule.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from .data.laser import laser_config_for
from .data.types import Sequence
from .errors import ConfigError, DataError
from .io import atomic_write_json
from .pipeline import PipelineConfig

SENSOR_CONFIG_FORMAT = "fusionmapping-sensor-config/1"
"""The ``format`` value of a sensor config file."""

FIELDS: dict[str, tuple[str | None, str]] = {
    "laser_height_m": ("laser", "laser_height_m"),
    "mask_below_m": ("mask", "below_m"),
    "mask_above_m": ("mask", "above_m"),
    "map_num_scans": ("local_map", "num_scans"),
    "stride": (None, "stride"),
}
"""Sensor config field -> (the PipelineConfig field holding the sub-config, or None for the
PipelineConfig itself; the attribute there). The only mapping between the file and the configs."""

_INT_FIELDS = ("map_num_scans", "stride")
_META_KEYS = ("format", "sequence")


@dataclass(frozen=True)
class SensorConfig:
    """What-if sensor settings; None = keep the command's value. Frozen and hashable: the viewer
    keys its frame cache on it."""

    laser_height_m: float | None = None
    """Height of the laser plane above the ground (m), for scans sliced out of the 3D scan; > 0."""
    mask_below_m: float | None = None
    """3D-Mask lower boundary L_l: the scan shifted down by this (m, paper Eq. 4); >= 0."""
    mask_above_m: float | None = None
    """3D-Mask upper boundary L_u: the scan shifted up by this (m, paper Eq. 5); >= 0."""
    map_num_scans: int | None = None
    """Scans merged into Map_t: the current one and the ones before it (paper Eq. 3: 5); >= 1."""
    stride: int | None = None
    """Pseudo-LiDAR pixel stride: every stride-th pixel in u and v is back-projected; >= 1."""

    def __post_init__(self) -> None:
        for name in FIELDS:
            value = getattr(self, name)
            if value is None:
                continue
            if name in _INT_FIELDS:
                if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                    raise ConfigError(f"sensor config field {name!r}: must be a whole number >= 1, got {value!r}")
            else:
                if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                    raise ConfigError(f"sensor config field {name!r}: must be a finite number of metres, got {value!r}")
                if value < 0 or (name == "laser_height_m" and value == 0):
                    bound = "> 0" if name == "laser_height_m" else ">= 0"
                    raise ConfigError(f"sensor config field {name!r}: must be {bound} m, got {value!r}")
                object.__setattr__(self, name, float(value))
        if self.mask_below_m == 0 and self.mask_above_m == 0:
            raise ConfigError("sensor config fields 'mask_below_m' and 'mask_above_m': the 3D-Mask needs a "
                              "positive height (both are 0)")

    # -- the rule --------------------------------------------------------------------------------

    def apply(self, config: PipelineConfig, sequence: Sequence) -> PipelineConfig:
        """``config`` with this file's fields in it (the fields left out keep ``config``'s values).

        The laser plane needs the sequence: ``config.laser`` None means the platform's laser
        (:func:`laser_config_for`: synthetic sequences state theirs), which the height then
        replaces. A ``config`` with no field set here comes back unchanged (the same object).
        """
        subs: dict[str, dict[str, Any]] = {}
        top: dict[str, Any] = {}
        for name, (sub, attr) in FIELDS.items():
            value = getattr(self, name)
            if value is None:
                continue
            if sub is None:
                top[attr] = value
            else:
                subs.setdefault(sub, {})[attr] = value
        if not subs and not top:
            return config
        for sub, values in subs.items():
            current = getattr(config, sub)
            if sub == "laser" and current is None:
                current = laser_config_for(sequence)
            top[sub] = replace(current, **values)   # the sub-config's own checks run here
        return replace(config, **top)

    def resolved(self, config: PipelineConfig, sequence: Sequence) -> "SensorConfig":
        """Every field set: this file's value, else the one ``config`` uses on ``sequence``."""
        applied = self.apply(config, sequence)
        values = {}
        for name, (sub, attr) in FIELDS.items():
            holder = applied if sub is None else getattr(applied, sub)
            if sub == "laser" and holder is None:
                holder = laser_config_for(sequence)
            values[name] = getattr(holder, attr)
        return SensorConfig(**values)

    def changed(self, config: PipelineConfig, sequence: Sequence) -> dict[str, tuple[Any, Any]]:
        """{field: (the command's value, this file's)} where the file changes ``config`` on ``sequence``."""
        before = SensorConfig().resolved(config, sequence)
        return {name: (getattr(before, name), getattr(self, name)) for name in FIELDS
                if getattr(self, name) is not None and getattr(self, name) != getattr(before, name)}

    # -- the file --------------------------------------------------------------------------------

    def as_json(self, sequence: str | None = None) -> dict[str, Any]:
        """The file's object: ``format``, ``sequence`` (when given) and the fields that are set."""
        out: dict[str, Any] = {"format": SENSOR_CONFIG_FORMAT}
        if sequence is not None:
            out["sequence"] = str(sequence)
        out.update({name: getattr(self, name) for name in FIELDS if getattr(self, name) is not None})
        return out

    @classmethod
    def from_json(cls, obj: Any, path: str | Path | None = None) -> "SensorConfig":
        """Parse a file's object; a bad one raises DataError naming ``path`` and the field."""
        where = path if path is not None else "sensor config"
        if not isinstance(obj, dict):
            raise DataError(where, f"is not a sensor config: expected a JSON object, got {type(obj).__name__}")
        fmt = obj.get("format", SENSOR_CONFIG_FORMAT)
        if fmt != SENSOR_CONFIG_FORMAT:
            raise DataError(where, f"field 'format': expected {SENSOR_CONFIG_FORMAT!r}, got {fmt!r}")
        unknown = sorted(k for k in obj if k not in FIELDS and k not in _META_KEYS)
        if unknown:
            raise DataError(where, f"unknown field {unknown[0]!r} (the fields are {', '.join(FIELDS)})")
        try:
            return cls(**{k: obj[k] for k in FIELDS if k in obj})
        except ConfigError as e:
            raise DataError(where, str(e).removeprefix("sensor config ")) from None


def load_sensor_config(path: str | Path) -> SensorConfig:
    """Read a sensor config file; a missing, unreadable or bad one raises DataError naming it
    (and the field, where one is at fault)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise DataError(path, "no such sensor config file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataError(path, f"cannot be read ({type(e).__name__}: {e})") from None
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise DataError(path, f"is not JSON (line {e.lineno}, column {e.colno}: {e.msg})") from None
    return SensorConfig.from_json(obj, path)


def save_sensor_config(path: str | Path, sensor: SensorConfig, *, sequence: str | None = None) -> Path:
    """Write ``sensor`` to ``path`` atomically (parents created); returns the path. Raises
    OutputError naming the path when it cannot be written."""
    path = Path(path)
    atomic_write_json(path, sensor.as_json(sequence))
    return path


def with_sensor_config(sensor: SensorConfig | None, config: PipelineConfig, sequence: Sequence, *,
                       source: str) -> tuple[PipelineConfig, list[str]]:
    """A command's ``--sensor-config``: (``config`` with ``sensor`` applied, notes), the notes saying
    which of the command's values the file (named ``source``) replaced, e.g. ``robot.json sets
    stride = 4 (was 2)``. ``sensor`` None: ``config`` unchanged, no notes."""
    if sensor is None:
        return config, []
    notes = [f"{source} sets {name} = {new} (was {old})" for name, (old, new) in sensor.changed(config, sequence).items()]
    return sensor.apply(config, sequence), notes


__all__ = ["FIELDS", "SENSOR_CONFIG_FORMAT", "SensorConfig", "load_sensor_config",
           "save_sensor_config", "with_sensor_config"]
