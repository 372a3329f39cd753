"""The console's pictures as text: the joystick workspace from above and from the side with
the E-DKB, handle, proxy and set point, and the vehicle's scan with the d_sf circle.

Pure functions of a telemetry message (``haptic.console_link``) to :class:`rich.text.Text`, so
they are tested without a terminal. Terminal cells are about twice as tall as wide, so one
metre spans twice as many columns as rows; body x (forward) points up the screen and body y
(left) to the left in the views from above.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from rich.text import Text

CELL_ASPECT = 2.0
"""Columns per row for the same distance (a terminal cell is about twice as tall as wide)."""

# Layers, lowest first: a cell shows the highest layer drawn into it.
_RING, _OUTLINE, _SCAN, _MARK = range(4)


class Canvas:
    """A ``cols`` x ``rows`` character grid over a square of ``half_m`` metres around the
    origin; :meth:`plot` takes screen-plane coordinates (right, up) in metres, as arrays."""

    def __init__(self, cols: int, rows: int, half_m: float) -> None:
        self.cols = max(cols, 8)
        self.rows = max(rows, 4)
        half_m = max(half_m, 1e-6)
        self.scale = min((self.rows - 1) / 2.0 / half_m,
                         (self.cols - 1) / 2.0 / half_m / CELL_ASPECT)
        self.chars = np.full((self.rows, self.cols), " ", dtype="<U1")
        self.style_of = np.zeros((self.rows, self.cols), dtype=int)
        self.layers = np.full((self.rows, self.cols), -1)
        self.styles: list[str | None] = [None]

    def cells(self, right_m: np.ndarray, up_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rows, cols) of the points that fall on the canvas."""
        right = np.atleast_1d(np.asarray(right_m, dtype=float))
        up = np.atleast_1d(np.asarray(up_m, dtype=float))
        with np.errstate(invalid="ignore"):
            col = np.rint((self.cols - 1) / 2.0 + right * self.scale * CELL_ASPECT)
            row = np.rint((self.rows - 1) / 2.0 - up * self.scale)
        ok = (np.isfinite(col) & np.isfinite(row) & (row >= 0) & (row < self.rows)
              & (col >= 0) & (col < self.cols))
        return row[ok].astype(int), col[ok].astype(int)

    def plot(self, right_m: np.ndarray | float, up_m: np.ndarray | float, char: str,
             style: str | None, layer: int) -> None:
        """Draw ``char`` at the points, except in cells a higher layer holds."""
        row, col = self.cells(np.asarray(right_m), np.asarray(up_m))
        keep = self.layers[row, col] <= layer
        row, col = row[keep], col[keep]
        self.styles.append(style)
        self.chars[row, col] = char
        self.style_of[row, col] = len(self.styles) - 1
        self.layers[row, col] = layer

    def polyline(self, right_m: np.ndarray, up_m: np.ndarray, char: str, style: str,
                 layer: int, closed: bool = True) -> None:
        """A line through the points, sampled densely enough to leave no gaps."""
        pts = np.stack((np.asarray(right_m, dtype=float), np.asarray(up_m, dtype=float)), axis=1)
        if closed and len(pts) > 1:
            pts = np.vstack((pts, pts[:1]))
        if len(pts) < 2:
            self.plot(pts[:, 0], pts[:, 1], char, style, layer)
            return
        seg = np.diff(pts, axis=0)
        cells = np.abs(seg * self.scale * np.array([CELL_ASPECT, 1.0])).max(axis=1)
        n = int(np.nan_to_num(cells, nan=0.0).max(initial=0.0)) + 2
        s = np.linspace(0.0, 1.0, n)
        samples = pts[:-1, None, :] + s[None, :, None] * seg[:, None, :]
        self.plot(samples[..., 0].ravel(), samples[..., 1].ravel(), char, style, layer)

    def circle(self, radius_m: float, char: str, style: str, layer: int) -> None:
        """A circle about the origin."""
        if not (math.isfinite(radius_m) and radius_m > 0.0):
            return
        theta = np.linspace(0.0, 2.0 * math.pi, 97)[:-1]
        self.polyline(radius_m * np.cos(theta), radius_m * np.sin(theta), char, style, layer)

    def text(self) -> Text:
        """The grid as styled text, one line a row (runs of one style appended at once)."""
        out = Text(no_wrap=True, overflow="crop")
        for r in range(self.rows):
            line, styles = self.chars[r], self.style_of[r]
            breaks = np.flatnonzero(np.diff(styles)) + 1
            for a, b in zip(np.r_[0, breaks], np.r_[breaks, self.cols], strict=True):
                out.append("".join(line[a:b]), self.styles[int(styles[a])])
            if r < self.rows - 1:
                out.append("\n")
        return out


def _outline_points(outline: dict, horizontal: bool) -> tuple[np.ndarray, np.ndarray, bool]:
    """Screen points (right, up) of an outline's extents, clipped at the origin; and whether
    any extent is negative (the origin itself outside: inside d_sf)."""
    theta = np.radians(np.asarray(outline["bearing_deg"], dtype=float))
    extent = np.asarray([np.nan if e is None else e for e in outline["extent_m"]], dtype=float)
    inside = bool(np.nanmin(extent) < 0.0) if extent.size else False
    r = np.clip(np.nan_to_num(extent, nan=0.0), 0.0, None)
    if horizontal:  # body x up, body y to the left
        return -r * np.sin(theta), r * np.cos(theta), inside
    return r * np.cos(theta), r * np.sin(theta), inside  # body x right, body z up


def _vec(v: Sequence[float | None] | None) -> np.ndarray | None:
    if v is None or any(x is None for x in v):
        return None
    return np.asarray(v, dtype=float)


def workspace_view(telemetry: dict, workspace_m: float, cols: int, rows: int,
                   horizontal: bool = True) -> Text:
    """The joystick workspace from above (``horizontal``) or from the side: the workspace
    edge, the E-DKB (green; red where the origin is outside it), the handle ``H``, the proxy
    ``P`` and the set point ``S`` (``k_s v*``, the deflection of the commanded velocity)."""
    canvas = Canvas(cols, rows, workspace_m * 1.05)
    canvas.circle(workspace_m, "·", "grey42", _RING)
    outline = telemetry.get("outline") if horizontal else telemetry.get("side")
    if outline is not None:
        canvas.circle(outline["radius_m"], "·", "grey62", _RING)
        right, up, inside = _outline_points(outline, horizontal)
        canvas.polyline(right, up, "•", "bold red" if inside else "green", _OUTLINE)
    snap = telemetry.get("snapshot") or {}
    k_s = (snap.get("gains") or {}).get("k_s") or 0.0
    canvas.plot(0.0, 0.0, "+", "grey70", _MARK)
    v_star = _vec(snap.get("v_star"))
    marks = (("S", None if v_star is None else k_s * v_star, "bold yellow"),
             ("P", _vec(snap.get("proxy_m")), "bold magenta"),
             ("H", _vec(snap.get("handle_m")), "bold cyan"))
    for char, p, style in marks:
        if p is not None:
            if horizontal:
                canvas.plot(-float(p[1]), float(p[0]), char, style, _MARK)
            else:
                canvas.plot(float(p[0]), float(p[2]), char, style, _MARK)
    return canvas.text()


def scan_view(telemetry: dict, d_sf_m: float, cols: int, rows: int) -> Text:
    """The vehicle's scan from above (body x up): the nearest return per bearing bin, the
    nearest of all in red, the d_sf circle, the vehicle ``^`` at the centre and the set point
    direction; the scale fits the returns (at least 2.5 d_sf)."""
    scan = telemetry.get("scan") or {"azimuth_rad": [], "range_m": []}
    az = np.asarray(scan["azimuth_rad"], dtype=float)
    rng = np.asarray(scan["range_m"], dtype=float)
    half = 2.5 * d_sf_m
    if rng.size:
        half = max(half, min(float(np.percentile(rng, 90)) * 1.1, 12.0))
    canvas = Canvas(cols, rows, half)
    canvas.circle(d_sf_m, "o", "red", _RING)
    right, up = -rng * np.sin(az), rng * np.cos(az)
    canvas.plot(right, up, "•", "bright_white", _SCAN)
    if rng.size:
        k = int(np.argmin(rng))
        canvas.plot(float(right[k]), float(up[k]), "X", "bold red", _MARK)
    snap = telemetry.get("snapshot") or {}
    v = _vec(snap.get("v_star"))
    if v is not None and float(np.hypot(v[0], v[1])) > 1e-3:
        u = v[:2] / float(np.hypot(v[0], v[1]))
        s = np.linspace(0.15, 0.6, 6) * d_sf_m
        canvas.plot(-u[1] * s, u[0] * s, "∙", "yellow", _SCAN)
    canvas.plot(0.0, 0.0, "^", "bold cyan", _MARK)
    return canvas.text()
