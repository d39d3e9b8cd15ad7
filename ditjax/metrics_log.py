"""Training metrics: one JSON object per line in `RUN/metrics.jsonl`, and a loss-curve PNG drawn with OpenCV."""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np


class MetricsLog:
    """Append-only JSONL log; on resume, rows past the resumed step are dropped so the file stays consistent."""

    def __init__(self, run_dir, *, start_step: int = 0):
        self.path = Path(run_dir) / "metrics.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        kept = [r for r in self.rows() if r.get("step", 0) <= start_step] if start_step > 0 else []
        tmp = self.path.with_name(".metrics.jsonl.tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in kept))
        os.replace(tmp, self.path)

    def write(self, row: dict) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(row, default=lambda v: v.item() if hasattr(v, "item") else str(v)) + "\n")

    def rows(self) -> list[dict]:
        if not self.path.exists():
            return []
        return [json.loads(line) for line in self.path.read_text().splitlines() if line.strip()]

    def plot(self, key: str = "loss") -> Path | None:
        pts = [(r["step"], r[key]) for r in self.rows() if key in r and math.isfinite(r[key])]
        if len(pts) < 2:
            return None
        out = self.path.with_name(f"{key}_curve.png")
        try:
            import cv2  # noqa: F401
        except ImportError:
            print(f"loss curve skipped: OpenCV is not installed (the data is in {self.path})")
            return None
        plot_curve(np.array(pts, dtype=np.float64), out, title=f"{key} vs step", log_y=True)
        return out


def plot_curve(xy: np.ndarray, path, *, title: str = "", log_y: bool = False, size=(800, 480)) -> None:
    """A minimal line plot with axes and tick labels (no plotting dependency), written atomically."""
    import cv2

    w, h = size
    left, right, top, bottom = 80, 20, 40, 50
    img = np.full((h, w, 3), 255, np.uint8)
    x, y = xy[:, 0], xy[:, 1]
    if log_y:
        y = np.log10(np.maximum(y, 1e-12))
    x0, x1 = float(x.min()), float(x.max()) if x.max() > x.min() else float(x.min()) + 1
    y0, y1 = float(y.min()), float(y.max()) if y.max() > y.min() else float(y.min()) + 1
    pad = 0.05 * (y1 - y0)
    y0, y1 = y0 - pad, y1 + pad

    def px(xv, yv):
        return (int(left + (xv - x0) / (x1 - x0) * (w - left - right)),
                int(h - bottom - (yv - y0) / (y1 - y0) * (h - top - bottom)))

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for i in range(5):
        yv = y0 + (y1 - y0) * i / 4
        p = px(x0, yv)
        cv2.line(img, (left - 4, p[1]), (w - right, p[1]), (225, 225, 225), 1)
        label = f"{10 ** yv:.3g}" if log_y else f"{yv:.3g}"
        cv2.putText(img, label, (5, p[1] + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        xv = x0 + (x1 - x0) * i / 4
        q = px(xv, y0)
        cv2.putText(img, f"{xv:.0f}", (q[0] - 15, h - bottom + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    pts = np.array([px(a, b) for a, b in zip(x, y)], np.int32)
    cv2.polylines(img, [pts], False, (200, 60, 20), 2, cv2.LINE_AA)
    cv2.putText(img, title + (" (log scale)" if log_y else ""), (left, 25), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "step", (w // 2, h - 12), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp.png")
    cv2.imwrite(str(tmp), img)
    os.replace(tmp, path)
