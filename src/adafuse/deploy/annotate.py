"""Annotated frames and videos for ``adafuse detect``.

A frame is drawn as one panel per sensor the model reads (RGB, then jet depth), side by side,
each with the detections above a drawing threshold: a box in the colour of the modality the
gate trusts most for it (`MODALITY_COLORS`: rgb orange, depth blue, flow green), its score
above it; and a gate-weight bar at the top left of the first panel: the frame's weight per
modality as a stacked bar, the values written under it.
A missing sensor's panel is grey with "<sensor> missing".

Videos: MP4 through OpenCV's ``VideoWriter`` (codec ``mp4v``); where that codec cannot be
opened (an OpenCV without FFmpeg), an animated GIF through Pillow instead, at half size and
at most `GIF_MAX_FRAMES` frames (evenly kept), since a GIF holds every frame uncompressed in
memory until it is written.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from adafuse.core.errors import AdafuseError
from adafuse.deploy.detector import FrameDetections

__all__ = ["GIF_MAX_FRAMES", "MODALITY_COLORS", "VideoSink", "draw_frame"]

# BGR colours of the modalities in boxes and the gate bar.
MODALITY_COLORS: dict[str, tuple[int, int, int]] = {
    "rgb": (0, 140, 255),      # orange
    "depth": (255, 160, 0),    # blue
    "flow": (60, 200, 60),     # green
    "rgb+depth": (200, 80, 200),
}
_FALLBACK_COLOR = (200, 200, 200)
GIF_MAX_FRAMES = 300
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _color(weights: np.ndarray, modalities: Sequence[str]) -> tuple[int, int, int]:
    """The colour of the modality with the largest weight (mixing orange and blue would give
    an unreadable grey)."""
    w = np.nan_to_num(np.asarray(weights, np.float64))
    if w.size == 0 or w.max() <= 0:
        return _FALLBACK_COLOR
    return MODALITY_COLORS.get(modalities[int(w.argmax())], _FALLBACK_COLOR)


def _text_scale(width: int) -> float:
    return float(np.clip(width / 1000, 0.3, 0.6))


def _missing_panel(height: int, width: int, sensor: str) -> np.ndarray:
    panel = np.full((height, width, 3), 64, np.uint8)
    text = f"{sensor} missing"
    scale = max(0.4, width / 640)
    (tw, th), _ = cv2.getTextSize(text, _FONT, scale, 1)
    cv2.putText(panel, text, ((width - tw) // 2, (height + th) // 2), _FONT, scale,
                (220, 220, 220), 1, cv2.LINE_AA)
    return panel


def _gate_bar(img: np.ndarray, result: FrameDetections) -> None:
    """Stacked bar of the frame's weights, top left, with the values written beside it."""
    h, w = img.shape[:2]
    bar_w, bar_h, x0, y0 = max(40, w // 4), max(5, h // 40), 4, 4
    weights = np.nan_to_num(result.frame_weights.astype(np.float64))
    cv2.rectangle(img, (x0 - 1, y0 - 1), (x0 + bar_w + 1, y0 + bar_h + 1), (0, 0, 0), -1)
    x = x0
    total = weights.sum()
    for m, wt in zip(result.modalities, weights, strict=True):
        seg = int(round(bar_w * wt / total)) if total > 0 else 0
        if seg > 0:
            cv2.rectangle(img, (x, y0), (min(x + seg, x0 + bar_w), y0 + bar_h),
                          MODALITY_COLORS.get(m, _FALLBACK_COLOR), -1)
        x += seg
    parts = []
    for m, wt, p in zip(result.modalities, result.frame_weights, result.present, strict=True):
        parts.append(f"{m} {'missing' if not p else ('-' if np.isnan(wt) else f'{wt:.2f}')}")
    scale = _text_scale(w)
    (_, th), _ = cv2.getTextSize("0", _FONT, scale, 1)
    origin = (x0, y0 + bar_h + th + 4)  # below the bar, inside the panel
    cv2.putText(img, "  ".join(parts), origin, _FONT, scale, (0, 0, 0), 3, cv2.LINE_AA)
    cv2.putText(img, "  ".join(parts), origin, _FONT, scale, (255, 255, 255), 1, cv2.LINE_AA)


def draw_frame(views: dict[str, np.ndarray], result: FrameDetections, *,
               sensors: Sequence[str], size: tuple[int, int], draw_threshold: float = 0.3,
               caption: str | None = None) -> np.ndarray:
    """(H, W * len(sensors), 3) uint8 BGR: the sensors' views with the detections drawn.

    Args:
        views: sensor -> (H, W, 3) uint8 BGR image (RGB as BGR, depth as jet BGR); a missing
            sensor is drawn as a grey panel.
        result: the frame's detections, boxes (x1, y1, x2, y2) in the views' pixels.
        sensors: the panels, in order; size: (H, W) of a panel.
        draw_threshold: detections scoring below it are not drawn (all are in the results).
        caption: text at the bottom left of the first panel (e.g. the frame name).
    """
    h, w = size
    panels = []
    for sensor in sensors:
        view = views.get(sensor)
        panels.append(view.copy() if view is not None else _missing_panel(h, w, sensor))
    thick = max(1, w // 320)
    scale = _text_scale(w)
    order = np.argsort(result.scores)  # low scores first, so the best boxes are on top
    for i in order:
        score = float(result.scores[i])
        if score < draw_threshold:
            continue
        x1, y1, x2, y2 = (int(round(float(v))) for v in result.boxes[i])
        color = _color(result.weights[i], result.modalities)
        for panel in panels:
            # A dark outline keeps the box visible on jet depth of the same hue.
            cv2.rectangle(panel, (x1, y1), (x2, y2), (0, 0, 0), thick + 2, cv2.LINE_AA)
            cv2.rectangle(panel, (x1, y1), (x2, y2), color, thick, cv2.LINE_AA)
            cv2.putText(panel, f"{score:.2f}", (x1, max(10, y1 - 3)), _FONT, scale, color, 1,
                        cv2.LINE_AA)
    if panels:
        _gate_bar(panels[0], result)
        if caption:
            cv2.putText(panels[0], caption, (6, h - 6), _FONT, scale, (255, 255, 255), 1,
                        cv2.LINE_AA)
    return np.concatenate(panels, axis=1)


class VideoSink:
    """Frames of one sequence into ``<base>.mp4`` (OpenCV, codec mp4v) or, where that cannot
    be opened, ``<base>.gif`` (Pillow; half size, at most `GIF_MAX_FRAMES` frames).

    Args:
        base: output path without extension.
        fps: frames per second of the video.
        expected_frames: the sequence's frame count (to thin a GIF evenly).
        prefer: ``"mp4"`` or ``"gif"`` (the fallback, also selectable).
    """

    def __init__(self, *, base: Path, fps: float, expected_frames: int,
                 prefer: str = "mp4") -> None:
        if prefer not in ("mp4", "gif"):
            raise AdafuseError(f"video format must be mp4 or gif, got {prefer!r}")
        self.base = Path(base)
        self.fps = float(fps)
        self.prefer = prefer
        self.expected = max(1, int(expected_frames))
        self._writer: cv2.VideoWriter | None = None
        self._gif: list[np.ndarray] = []
        self._seen = 0
        self.path: Path | None = None
        self.frames_written = 0

    def _open(self, frame: np.ndarray) -> None:
        h, w = frame.shape[:2]
        if self.prefer == "mp4":
            path = self.base.with_suffix(".mp4")
            writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps,
                                     (w, h))
            if writer.isOpened():
                self._writer, self.path = writer, path
                return
            writer.release()
            path.unlink(missing_ok=True)
        self.path = self.base.with_suffix(".gif")

    def write(self, frame: np.ndarray) -> None:
        """Append one (H, W, 3) uint8 BGR frame (all frames of a sink share one size)."""
        if self.path is None:
            self._open(frame)
        if self._writer is not None:
            self._writer.write(np.ascontiguousarray(frame))
            self.frames_written += 1
            return
        # Keep frames evenly spaced over the sequence, at most GIF_MAX_FRAMES of them.
        step = max(1.0, self.expected / GIF_MAX_FRAMES)
        if int(self._seen / step) == len(self._gif) and len(self._gif) < GIF_MAX_FRAMES:
            small = cv2.resize(frame, (max(1, frame.shape[1] // 2), max(1, frame.shape[0] // 2)),
                               interpolation=cv2.INTER_AREA)
            self._gif.append(small[..., ::-1].copy())
            self.frames_written += 1
        self._seen += 1

    def close(self) -> Path | None:
        """Finish the file; returns its path (None if no frame was written)."""
        if self._writer is not None:
            self._writer.release()
            self._writer = None
        elif self._gif:
            from PIL import Image

            images = [Image.fromarray(f) for f in self._gif]
            step = max(1.0, self.expected / GIF_MAX_FRAMES)
            images[0].save(self.path, save_all=True, append_images=images[1:], loop=0,
                           duration=max(20, int(round(1000 * step / self.fps))))
            self._gif = []
        return self.path if self.frames_written else None
