"""Axes for the 2-D views: nice ticks, a data box mapped onto a fixed display rectangle.

numpy only. A Rerun Spatial2DView has no axes of its own and one scale for both
directions, so each 2-D view here maps its data box ``[x0, x1] × [y0, y1]``
(physical units, the data range padded by 6 %) onto the display rectangle
``[0, DISPLAY_W] × [−DISPLAY_H, 0]`` with a ``Transform3D`` (scale
``[sx, −sy, 1]``: y points up on screen), and draws the frame, the ticks (at
multiples of a 1-2-5 step inside the box), a faint grid, the tick
labels and the axis titles as entities in physical units under the same
transform. The blueprint's ``VisualBounds2D`` is then the same for every box
(:func:`visual_bounds`), so the views never clip and never distort, and the data
keep their physical values (hover shows them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DISPLAY_W", "DISPLAY_H", "MARGINS", "AxisBox", "nice_ticks", "fit_box",
           "visual_bounds", "format_tick"]

#: The display rectangle every data box is mapped onto (scene units).
DISPLAY_W = 160.0
DISPLAY_H = 100.0
#: Room around it for the tick labels and the axis titles: left, right, top, bottom.
MARGINS = (30.0, 10.0, 16.0, 26.0)
#: Padding of the data range inside the box, as a fraction of the span.
PAD = 0.06


def nice_step(span: float, n: int = 5) -> float:
    """A step of 1, 2 or 5 × 10^k giving about `n` intervals over `span`."""
    if not (math.isfinite(span) and span > 0):
        return 1.0
    raw = span / max(n, 1)
    k = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10 ** k >= raw * (1 - 1e-12):
            return m * 10 ** k
    return 10.0 ** (k + 1)


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """Tick values on a 1-2-5 step covering ``[lo, hi]`` (the first ≤ lo, the last ≥ hi)."""
    step = nice_step(hi - lo, n)
    a = math.floor(lo / step + 1e-9)
    b = math.ceil(hi / step - 1e-9)
    return np.arange(a, b + 1) * step


def format_tick(v: float, step: float) -> str:
    """`v` with as many decimals as `step` needs (and −0 shown as 0)."""
    decimals = max(0, -math.floor(math.log10(step) + 1e-9)) if step > 0 else 0
    if abs(v) >= 1e5 or (v != 0 and abs(v) < 1e-4 and decimals > 6):
        return f"{v:.3g}"
    text = f"{v:.{decimals}f}"
    return "0" if float(text) == 0 else text


@dataclass(frozen=True)
class AxisBox:
    """A data box on tick values and what draws it.

    Attributes
    ----------
    x0, x1, y0, y1 : float
        The box in physical units (the data range, padded).
    x_step, y_step : float
        Tick steps.
    """

    x0: float
    x1: float
    y0: float
    y1: float
    x_step: float
    y_step: float

    @property
    def scale(self) -> tuple[float, float]:
        """(sx, sy): display units per physical unit."""
        return DISPLAY_W / (self.x1 - self.x0), DISPLAY_H / (self.y1 - self.y0)

    def transform(self) -> tuple[list[float], list[float]]:
        """(scale, translation) of the Transform3D that maps the box onto the display rectangle."""
        sx, sy = self.scale
        return [sx, -sy, 1.0], [-self.x0 * sx, self.y0 * sy, 0.0]

    def contains(self, lo, hi) -> bool:
        return self.x0 <= lo[0] and hi[0] <= self.x1 and self.y0 <= lo[1] and hi[1] <= self.y1

    def too_big_for(self, lo, hi) -> bool:
        """Whether the data span is under a quarter of the box in either direction."""
        return ((hi[0] - lo[0]) < 0.25 * (self.x1 - self.x0)
                or (hi[1] - lo[1]) < 0.25 * (self.y1 - self.y0))

    def lines(self) -> list[np.ndarray]:
        """The frame and the tick marks (physical units)."""
        sx, sy = self.scale
        tx, ty = 2.0 / sy, 2.0 / sx  # tick length: 2 display units
        out = [np.array([[self.x0, self.y0], [self.x1, self.y0], [self.x1, self.y1],
                         [self.x0, self.y1], [self.x0, self.y0]])]
        for x in self.xticks():
            out.append(np.array([[x, self.y0], [x, self.y0 - tx]]))
        for y in self.yticks():
            out.append(np.array([[self.x0, y], [self.x0 - ty, y]]))
        return out

    def grid(self) -> list[np.ndarray]:
        """Faint grid lines at the inner ticks (physical units)."""
        out = [np.array([[x, self.y0], [x, self.y1]]) for x in self.xticks()]
        out += [np.array([[self.x0, y], [self.x1, y]]) for y in self.yticks()]
        return out

    def xticks(self) -> np.ndarray:
        """Multiples of the x step inside the box."""
        return _inside(self.x0, self.x1, self.x_step)

    def yticks(self) -> np.ndarray:
        return _inside(self.y0, self.y1, self.y_step)

    def labels(self, x_title: str, y_title: str) -> tuple[np.ndarray, list[str]]:
        """Positions (physical units) and texts of the tick labels and the two axis titles."""
        sx, sy = self.scale
        pos, text = [], []
        for x in self.xticks():
            pos.append([x, self.y0 - 6.0 / sy])
            text.append(format_tick(x, self.x_step))
        for y in self.yticks():
            pos.append([self.x0 - 13.0 / sx, y])
            text.append(format_tick(y, self.y_step))
        pos.append([0.5 * (self.x0 + self.x1), self.y0 - 14.0 / sy])
        text.append(x_title)
        pos.append([self.x0, self.y1 + 9.0 / sy])
        text.append(y_title)
        return np.array(pos), text


def _inside(a: float, b: float, step: float) -> np.ndarray:
    k0 = math.ceil(a / step - 1e-9)
    k1 = math.floor(b / step + 1e-9)
    return np.arange(k0, k1 + 1) * step


def fit_box(lo, hi, *, min_span=(1e-9, 1e-9), n_ticks: int = 5, pad: float = PAD) -> AxisBox:
    """The box around the data range ``lo`` … ``hi`` (each (x, y)), padded by `pad` of the span
    on each side (default 6 %), with ticks.

    A span under `min_span` (per axis) is widened to it around its centre, so a single
    point or a converged set of points still gets a readable box.
    """
    out = []
    for j in (0, 1):
        a, b = float(lo[j]), float(hi[j])
        if not (math.isfinite(a) and math.isfinite(b)):
            a, b = 0.0, 1.0
        floor = max(float(min_span[j]), 1e-9 * max(1.0, abs(a), abs(b)))
        if b - a < floor:
            c = 0.5 * (a + b)
            a, b = c - 0.5 * floor, c + 0.5 * floor
        room = pad * (b - a)
        a, b = a - room, b + room
        out.append((a, b, nice_step(b - a, n_ticks)))
    (x0, x1, xs), (y0, y1, ys) = out
    return AxisBox(x0, x1, y0, y1, xs, ys)


def visual_bounds() -> tuple[list[float], list[float]]:
    """(x_range, y_range) for ``rrb.VisualBounds2D``: the display rectangle and its margins."""
    left, right, top, bottom = MARGINS
    return [-left, DISPLAY_W + right], [-DISPLAY_H - top, bottom]
