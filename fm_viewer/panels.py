"""The 2D side of the page: camera image with the 3D-Mask, predicted depth, per-pixel error,
the per-frame metrics table and the metrics plot along the sequence.

The image functions at the top are pure numpy/OpenCV (unit-testable, used by the worker to
prepare panels ahead of time); :class:`Panels` owns the GUI handles and updates them in place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

import fusionmapping as fm

from .state import METRIC_LABELS, METRIC_NAMES

# colours (RGB)
LOWER_RGB = (0, 170, 255)
"""Lower 3D-Mask boundary L_l."""
UPPER_RGB = (150, 255, 0)
"""Upper 3D-Mask boundary L_u."""
MASK_TINT_RGB = (0, 255, 170)
PICK_RGB = (255, 40, 40)


# --------------------------------------------------------------------------- pure image helpers


def panel_scale(width: int, panel_width: int) -> float:
    """Factor from image pixels to panel pixels (never upsamples)."""
    return min(1.0, panel_width / float(width))


def resize(image: np.ndarray, scale: float, *, nearest: bool = False) -> np.ndarray:
    if scale >= 1.0:
        return np.ascontiguousarray(image)
    h, w = image.shape[:2]
    size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
    return cv2.resize(image, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


def colormap(values: np.ndarray, vmin: float, vmax: float, *, cmap: int = cv2.COLORMAP_TURBO) -> np.ndarray:
    """(..., 3) uint8 RGB of ``values`` mapped linearly from [vmin, vmax] through an OpenCV map."""
    v = np.asarray(values, dtype=np.float32)
    t = np.clip((v - vmin) / max(1e-9, vmax - vmin), 0.0, 1.0)
    t = np.nan_to_num(t, nan=0.0)
    idx = (t * 255.0 + 0.5).astype(np.uint8)
    lut = _lut(cmap)
    return lut[idx]


_LUTS: dict[int, np.ndarray] = {}


def _lut(cmap: int) -> np.ndarray:
    if cmap not in _LUTS:
        bgr = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cmap).reshape(256, 3)
        _LUTS[cmap] = np.ascontiguousarray(bgr[:, ::-1])
    return _LUTS[cmap]


def error_colormap(error_m: np.ndarray, max_error_m: float) -> np.ndarray:
    """Green (0) -> yellow -> red (``max_error_m`` and above); grey where the error is NaN."""
    e = np.asarray(error_m, dtype=np.float32)
    t = np.clip(np.nan_to_num(e / max(1e-9, max_error_m), nan=0.0), 0.0, 1.0)
    r = np.clip(2.0 * t, 0.0, 1.0)
    g = np.clip(2.0 * (1.0 - t), 0.0, 1.0)
    out = np.stack([r, g, np.zeros_like(t)], axis=-1)
    out = (out * 230 + 25).astype(np.uint8)
    out[~np.isfinite(e)] = (128, 128, 128)
    return out


def _polylines(canvas: np.ndarray, uv: np.ndarray, segment_id: np.ndarray, scale: float, rgb: tuple[int, int, int],
               thickness: int) -> None:
    """Draw consecutive rows with the same segment id as one polyline (NaN rows break it)."""
    uv = np.asarray(uv, dtype=np.float64)
    seg = np.asarray(segment_id)
    if len(uv) == 0:
        return
    ok = np.isfinite(uv).all(axis=1) & (seg >= 0)
    breaks = np.r_[True, (seg[1:] != seg[:-1]) | ~ok[1:] | ~ok[:-1]]
    starts = np.flatnonzero(breaks)
    ends = np.r_[starts[1:], len(uv)]
    lines = []
    for s, e in zip(starts, ends):
        if not ok[s]:
            continue
        pts = np.round(uv[s:e] * scale).astype(np.int32)
        if len(pts) >= 2:
            lines.append(pts.reshape(-1, 1, 2))
        else:
            cv2.circle(canvas, tuple(int(x) for x in pts[0]), thickness, rgb, -1, lineType=cv2.LINE_AA)
    if lines:
        cv2.polylines(canvas, lines, False, rgb, thickness, lineType=cv2.LINE_AA)


def mask_overlay(image: np.ndarray, mask_depth_m: np.ndarray | None, lower_uv: np.ndarray | None,
                 upper_uv: np.ndarray | None, segment_id: np.ndarray | None, panel_width: int) -> np.ndarray:
    """Image with the 3D-Mask tinted in and its projected lower/upper boundaries drawn."""
    s = panel_scale(image.shape[1], panel_width)
    out = resize(image, s).copy()
    if mask_depth_m is not None:
        m = resize((mask_depth_m > 0).astype(np.uint8), s, nearest=True).astype(bool)
        tint = np.array(MASK_TINT_RGB, np.float32)
        out[m] = (0.55 * out[m].astype(np.float32) + 0.45 * tint).astype(np.uint8)
    if segment_id is not None:
        th = max(1, int(round(2 * s)))
        if lower_uv is not None:
            _polylines(out, lower_uv, segment_id, s, LOWER_RGB, th)
        if upper_uv is not None:
            _polylines(out, upper_uv, segment_id, s, UPPER_RGB, th)
    return out


def depth_panel(depth_m: np.ndarray, panel_width: int, *, max_depth_m: float = fm.MAX_DEPTH_M) -> np.ndarray:
    """Predicted depth as a colour image (turbo, near = red... far = blue), black where 0."""
    s = panel_scale(depth_m.shape[1], panel_width)
    d = resize(depth_m.astype(np.float32), s, nearest=True)
    inv = np.where(d > 0, 1.0 / np.maximum(d, 1e-3), 0.0)
    # Inverse depth spreads the near range, where most structure is; 1/1 m .. 1/max m.
    out = colormap(inv, 1.0 / max_depth_m, 1.0 / 2.0)
    out[d <= 0] = 0
    return out


def error_panel(image: np.ndarray, pred_depth_m: np.ndarray, lidar_uv: np.ndarray, lidar_z: np.ndarray,
                panel_width: int, *, max_error_m: float = 2.0) -> tuple[np.ndarray, dict[str, float]]:
    """Per-pixel |predicted - LiDAR| depth error at the pixels projected LiDAR points hit.

    ``lidar_uv`` (L, 2) int pixels and ``lidar_z`` (L,) their LiDAR depth (the sparse projected
    LiDAR depth image); ``pred_depth_m`` (H, W) at the image's resolution. Returns the panel
    (dimmed grey image with error-coloured dots) and summary statistics.
    """
    s = panel_scale(image.shape[1], panel_width)
    grey = cv2.cvtColor(resize(image, s), cv2.COLOR_RGB2GRAY)
    out = np.repeat((grey * 0.35).astype(np.uint8)[..., None], 3, axis=2)
    u = np.asarray(lidar_uv, dtype=np.int64).reshape(-1, 2)[:, 0]
    v = np.asarray(lidar_uv, dtype=np.int64).reshape(-1, 2)[:, 1]
    stats: dict[str, float] = {"num_pixels": float(len(u))}
    if len(u) == 0:
        return out, stats
    if pred_depth_m.shape[:2] != image.shape[:2]:
        raise ValueError(f"predicted depth {pred_depth_m.shape} and image {image.shape[:2]} differ in size")
    gt = np.asarray(lidar_z, dtype=np.float32)
    pred = pred_depth_m[v, u]
    ok = pred > 0
    err = np.abs(pred[ok] - gt[ok])
    if len(err):
        stats.update(mae_m=float(err.mean()), median_m=float(np.median(err)),
                     rel_mean=float((err / gt[ok]).mean()))
    colours = error_colormap(err, max_error_m)
    pu = np.clip(np.round(u[ok] * s).astype(np.int32), 0, out.shape[1] - 1)
    pv = np.clip(np.round(v[ok] * s).astype(np.int32), 0, out.shape[0] - 1)
    # Draw the largest errors last so they are not hidden under small ones.
    order = np.argsort(err)
    out[pv[order], pu[order]] = colours[order]
    if s >= 0.75:  # at full-ish size single pixels are hard to see: thicken by one pixel
        out[np.clip(pv[order] + 1, 0, out.shape[0] - 1), pu[order]] = colours[order]
    return out, stats


def mark_pixel(panel: np.ndarray, uv: tuple[float, float], image_width: int) -> np.ndarray:
    """A copy of ``panel`` with a crosshair at image pixel ``uv``."""
    s = panel.shape[1] / float(image_width)
    out = panel.copy()
    c = (int(round(uv[0] * s)), int(round(uv[1] * s)))
    r = max(4, int(round(10 * s)))
    cv2.circle(out, c, r, PICK_RGB, 2, lineType=cv2.LINE_AA)
    cv2.line(out, (c[0] - 2 * r, c[1]), (c[0] - r, c[1]), PICK_RGB, 2)
    cv2.line(out, (c[0] + r, c[1]), (c[0] + 2 * r, c[1]), PICK_RGB, 2)
    cv2.line(out, (c[0], c[1] - 2 * r), (c[0], c[1] - r), PICK_RGB, 2)
    cv2.line(out, (c[0], c[1] + r), (c[0], c[1] + 2 * r), PICK_RGB, 2)
    return out


def encode_jpeg(image: np.ndarray, quality: int = 85) -> bytes:
    """RGB uint8 -> JPEG bytes (done in the worker, so drawing a cached frame encodes nothing)."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def set_gui_jpeg(handle: object, image: np.ndarray, jpeg: bytes | None) -> None:
    """Show ``image`` in a GUI image handle, sending ``jpeg`` (its pre-encoded bytes) if given.

    viser's ``GuiImageHandle.image`` setter re-encodes on every assignment; assigning the
    encoded payload prop directly skips that (and viser skips unchanged payloads).
    """
    if jpeg is not None and hasattr(handle, "_data") and hasattr(handle, "_format"):
        object.__setattr__(handle, "_image", image)
        handle._format = "jpeg"  # type: ignore[attr-defined]
        handle._data = jpeg  # type: ignore[attr-defined]
    else:
        handle.image = image  # type: ignore[attr-defined]


def placeholder(width: int, height: int, text: str) -> np.ndarray:
    out = np.full((height, width, 3), 32, np.uint8)
    cv2.putText(out, text, (10, height // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (200, 200, 200), 1, cv2.LINE_AA)
    return out


# --------------------------------------------------------------------------- metrics text


def fmt(v: float | int | None, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return f"{v:.{digits}f}"


def metrics_markdown(rows: list[tuple[str, dict[str, float | int | None]]]) -> str:
    """A markdown table: one column per (label, metrics) row given (A, and B in A/B mode)."""
    if not rows:
        return "_no model metrics (choose a variant)_"
    head = "| metric | " + " | ".join(label for label, _ in rows) + " |"
    sep = "|---|" + "---|" * len(rows)
    lines = [head, sep]
    for name in METRIC_NAMES:
        lines.append(f"| {METRIC_LABELS[name]} | " + " | ".join(fmt(m.get(name)) for _, m in rows) + " |")
    return "\n".join(lines)


@dataclass
class PanelImages:
    """The three prepared 2D panels of one frame (panel resolution, uint8 RGB)."""

    overlay: np.ndarray
    depth: np.ndarray | None
    error: np.ndarray | None

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in (self.overlay, self.depth, self.error) if a is not None)
