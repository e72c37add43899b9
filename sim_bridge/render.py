"""Draw a scenario's render primitives into an RGB uint8 array with PIL (headless).

Primitives (world coordinates, metres):
  ("circle", x, y, r, colour_key, filled)      ("line", x0, y0, x1, y1, colour_key, width_px)
  ("polygon", [(x, y), ...], colour_key)        ("polyline", [(x, y), ...], colour_key, width_px)
  ("arrow", x0, y0, x1, y1, colour_key)
colour_key is a string or a (family, index) tuple.
"""

from __future__ import annotations

import math

import numpy as np
from PIL import Image, ImageDraw

_PALETTE = [
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
]
_NAMED = {
    "wall": (90, 90, 90),
    "goal": (60, 180, 75),
    "rod": (40, 40, 40),
    "payload": (0, 0, 0),
    "link": (150, 150, 150),
    "wind": (120, 160, 230),
    "boat": (160, 110, 60),
    "goal_heading": (60, 180, 75),
    "heading": (214, 39, 40),
}
BACKGROUND = (250, 250, 250)


def _colour(key) -> tuple[int, int, int]:
    if isinstance(key, tuple):
        family, idx = key
        base = _PALETTE[idx % len(_PALETTE)]
        if family == "goal":
            r, g, b = (int(0.55 * c + 0.45 * 255) for c in base)  # lighter tint of the agent colour
            return r, g, b
        return base
    return _NAMED.get(key, (0, 0, 0))


def draw(bounds: tuple[float, float, float, float], prims: list[tuple], size: int = 400) -> np.ndarray:
    """Rasterise primitives into a [size, size, 3] uint8 image (y up)."""
    xmin, xmax, ymin, ymax = bounds
    sx, sy = size / (xmax - xmin), size / (ymax - ymin)

    def px(x: float, y: float) -> tuple[float, float]:
        return ((x - xmin) * sx, (ymax - y) * sy)

    img = Image.new("RGB", (size, size), BACKGROUND)
    d = ImageDraw.Draw(img)
    for p in prims:
        kind = p[0]
        if kind == "circle":
            _, x, y, r, key, filled = p
            cx, cy = px(x, y)
            rp = max(r * sx, 1.5)
            box = [cx - rp, cy - rp, cx + rp, cy + rp]
            col = _colour(key)
            if filled:
                d.ellipse(box, fill=col, outline=(0, 0, 0))
            else:
                d.ellipse(box, outline=col, width=2)
        elif kind == "line":
            _, x0, y0, x1, y1, key, w = p
            d.line([px(x0, y0), px(x1, y1)], fill=_colour(key), width=int(w))
        elif kind == "polygon":
            _, pts, key = p
            d.polygon([px(x, y) for x, y in pts], fill=_colour(key), outline=(0, 0, 0))
        elif kind == "polyline":
            _, pts, key, w = p
            d.line([px(x, y) for x, y in pts], fill=_colour(key), width=int(w))
        elif kind == "arrow":
            _, x0, y0, x1, y1, key = p
            a, b = px(x0, y0), px(x1, y1)
            col = _colour(key)
            d.line([a, b], fill=col, width=2)
            ang = math.atan2(b[1] - a[1], b[0] - a[0])
            hl = 8
            for da in (2.6, -2.6):
                d.line(
                    [b, (b[0] + hl * math.cos(ang + da), b[1] + hl * math.sin(ang + da))], fill=col, width=2
                )
        else:
            raise ValueError(f"unknown render primitive {kind!r}")
    return np.asarray(img, dtype=np.uint8).copy()
