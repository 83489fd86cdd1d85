"""Plots as inline SVG, drawn on the server: no JavaScript library, no CDN, nothing to fetch.

Every function returns `Markup` (already escaped) sized by a viewBox, so a chart scales with the
page. Points are downsampled before drawing, so a chart costs the same however long a curve is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from markupsafe import Markup, escape

# Okabe-Ito: distinguishable for colour-blind readers and in grey.
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
MAX_POINTS = 200


def colour(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def downsample(values: Sequence[Any], max_points: int = MAX_POINTS) -> list[Any]:
    """At most `max_points` evenly spaced items, the first and last kept."""
    n = len(values)
    if n <= max_points:
        return list(values)
    step = (n - 1) / (max_points - 1)
    return [values[round(i * step)] for i in range(max_points)]


def _ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    if hi <= lo:
        return [lo]
    raw = (hi - lo) / count
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    out, v = [], first
    while v <= hi + step * 1e-9:
        out.append(round(v, 10))
        v += step
    return out


def _fmt(v: float) -> str:
    if abs(v) >= 10000:
        return f"{v / 1000:.0f}k"
    if abs(v) >= 1000:
        return f"{v / 1000:.1f}k".replace(".0k", "k")
    return f"{v:.3g}"


class Frame:
    """Axes of one chart: data coordinates to pixels, with ticks and labels."""

    W, H, L, R, T, B = 560, 260, 52, 12, 12, 40

    def __init__(
        self, x: tuple[float, float], y: tuple[float, float], xlabel: str, ylabel: str
    ) -> None:
        self.x0, self.x1 = x if x[1] > x[0] else (x[0] - 1, x[0] + 1)
        self.y0, self.y1 = y if y[1] > y[0] else (y[0] - 1, y[0] + 1)
        self.xlabel, self.ylabel = xlabel, ylabel

    def px(self, x: float) -> float:
        return round(self.L + (x - self.x0) / (self.x1 - self.x0) * (self.W - self.L - self.R), 1)

    def py(self, y: float) -> float:
        return round(
            self.H - self.B - (y - self.y0) / (self.y1 - self.y0) * (self.H - self.T - self.B), 1
        )

    def axes(self) -> list[str]:
        out = []
        for t in _ticks(self.x0, self.x1):
            out.append(
                f'<line class="grid" x1="{self.px(t)}" x2="{self.px(t)}" y1="{self.T}" y2="{self.H - self.B}"/>'
                f'<text class="tick" x="{self.px(t)}" y="{self.H - self.B + 14}" text-anchor="middle">{_fmt(t)}</text>'
            )
        for t in _ticks(self.y0, self.y1):
            out.append(
                f'<line class="grid" x1="{self.L}" x2="{self.W - self.R}" y1="{self.py(t)}" y2="{self.py(t)}"/>'
                f'<text class="tick" x="{self.L - 5}" y="{self.py(t) + 4}" text-anchor="end">{_fmt(t)}</text>'
            )
        out.append(
            f'<text class="label" x="{(self.L + self.W - self.R) / 2}" y="{self.H - 6}" text-anchor="middle">{escape(self.xlabel)}</text>'
        )
        out.append(
            f'<text class="label" transform="translate(13 {(self.T + self.H - self.B) / 2}) rotate(-90)" '
            f'text-anchor="middle">{escape(self.ylabel)}</text>'
        )
        return out

    def svg(self, body: list[str], title: str, legend: list[tuple[str, str]] = ()) -> Markup:  # type: ignore[assignment]
        leg = "".join(
            f'<g transform="translate({self.L + 8 + 130 * i} {self.T + 4})"><rect width="10" height="10" fill="{c}"/>'
            f'<text class="tick" x="14" y="9">{escape(name)}</text></g>'
            for i, (name, c) in enumerate(legend)
        )
        return Markup(
            f'<svg class="chart" viewBox="0 0 {self.W} {self.H}" role="img" aria-label="{escape(title)}">'
            f"<title>{escape(title)}</title>{''.join(self.axes())}{''.join(body)}{leg}</svg>"
        )


def _path(frame: Frame, pts: Sequence[tuple[float, float]]) -> str:
    return " ".join(
        f"{'M' if i == 0 else 'L'}{frame.px(x)},{frame.py(y)}" for i, (x, y) in enumerate(pts)
    )


def band_chart(
    restarts: Sequence[Sequence[dict[str, Any]]],
    key: str,
    ylabel: str,
    title: str,
    y_range: tuple[float, float] | None = None,
) -> Markup | None:
    """Learning curves of a job's restarts: each restart thin, the mean bold, a band from the
    lowest to the highest restart at each evaluation point (points align by index: every restart
    of a job evaluates at the same cadence of env steps)."""
    curves = [downsample([p for p in c if p.get(key) is not None]) for c in restarts]
    curves = [c for c in curves if c]
    if not curves:
        return None
    xs = [p["env_steps"] for c in curves for p in c]
    ys = [float(p[key]) for c in curves for p in c]
    frame = Frame((0, max(xs)), y_range or (min(0.0, min(ys)), max(ys)), "env steps", ylabel)
    body: list[str] = []
    length = min(len(c) for c in curves)
    if len(curves) > 1 and length > 0:
        at = [
            (curves[0][i]["env_steps"], [float(c[i][key]) for c in curves]) for i in range(length)
        ]
        upper = [(x, max(v)) for x, v in at]
        lower = [(x, min(v)) for x, v in reversed(at)]
        body.append(f'<path class="band" d="{_path(frame, upper + lower)} Z" fill="{colour(0)}"/>')
        for c in curves:
            body.append(
                f'<path class="thin" d="{_path(frame, [(p["env_steps"], float(p[key])) for p in c])}" stroke="{colour(0)}"/>'
            )
        mean = [(x, sum(v) / len(v)) for x, v in at]
    else:
        mean = [(p["env_steps"], float(p[key])) for p in curves[0]]
    body.append(f'<path class="line" d="{_path(frame, mean)}" stroke="{colour(0)}"/>')
    body += [
        f'<circle cx="{frame.px(x)}" cy="{frame.py(y)}" r="2.5" fill="{colour(0)}"/>'
        for x, y in mean
    ]
    legend = (
        [(f"mean of {len(curves)} restarts, band: min to max", colour(0))]
        if len(curves) > 1
        else []
    )
    return frame.svg(body, title, legend)


def outcome_chart(series: dict[str, list[tuple[int, float, int]]], title: str) -> Markup | None:
    """Outcome against team size, one line per algorithm: points (n, mean success %, cases)."""
    if not series:
        return None
    ns = [n for pts in series.values() for n, _, _ in pts]
    frame = Frame(
        (min(ns) - 0.5, max(ns) + 0.5), (0, 100), "team size n (agents)", "success rate %"
    )
    body, legend = [], []
    for i, (algorithm, pts) in enumerate(sorted(series.items())):
        pts = sorted(pts)
        c = colour(i)
        if len(pts) > 1:
            body.append(
                f'<path class="line" d="{_path(frame, [(n, y) for n, y, _ in pts])}" stroke="{c}"/>'
            )
        for n, y, count in pts:
            r = min(9.0, 2.5 + math.log1p(count))
            body.append(
                f'<circle cx="{frame.px(n)}" cy="{frame.py(y)}" r="{r:.1f}" fill="{c}" fill-opacity="0.8">'
                f"<title>{escape(algorithm)}: n={n}, {y:.1f}% over {count} case(s)</title></circle>"
            )
        legend.append((algorithm, c))
    return frame.svg(body, title, legend)


def _viridis(v: float) -> str:
    """A perceptually ordered ramp (viridis, five stops, linear between them)."""
    stops = ((68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37))
    v = min(max(v, 0.0), 1.0) * (len(stops) - 1)
    i = min(int(v), len(stops) - 2)
    f = v - i
    r, g, b = (round(a + (b - a) * f) for a, b in zip(stops[i], stops[i + 1]))
    return f"#{r:02x}{g:02x}{b:02x}"


def attention_map(
    attention: Sequence[Sequence[float]], view: dict[str, Sequence[Sequence[float]]], title: str
) -> Markup:
    """CBAM's spatial attention over one agent's egocentric grid, with what the grid shows drawn
    on top: other agents (white dots), obstacles and landmark bodies (dark squares), cells beyond
    the wall (hatched), ring slots (rings). Row 0 of the grid is the southmost (+y up)."""
    g = len(attention)
    cell = 24
    flat = [v for row in attention for v in row]
    lo, hi = min(flat), max(flat)
    span = hi - lo if hi > lo else 1.0
    out = []
    for r in range(g):
        y = (g - 1 - r) * cell
        for c in range(g):
            x = c * cell
            v = attention[r][c]
            out.append(
                f'<rect x="{x}" y="{y}" width="{cell}" height="{cell}" fill="{_viridis((v - lo) / span)}">'
                f"<title>attention {v:.3f}</title></rect>"
            )
            cx, cy = x + cell / 2, y + cell / 2
            if view.get("walls") and view["walls"][r][c] > 0:
                out.append(
                    f'<rect x="{x}" y="{y}" width="{cell}" height="{cell}" fill="url(#hatch)"/>'
                )
            if view.get("solids") and view["solids"][r][c] > 0:
                out.append(
                    f'<rect x="{x + 6}" y="{y + 6}" width="{cell - 12}" height="{cell - 12}" fill="#222" opacity="0.85"/>'
                )
            if view.get("slots") and view["slots"][r][c] > 0:
                out.append(
                    f'<circle cx="{cx}" cy="{cy}" r="7" fill="none" stroke="#fff" stroke-width="1.5"/>'
                )
            if view.get("agents") and view["agents"][r][c] > 0:
                out.append(
                    f'<circle cx="{cx}" cy="{cy}" r="4" fill="#fff" stroke="#000" stroke-width="1"/>'
                )
    mid = (g // 2) * cell
    out.append(
        f'<rect x="{mid + 1}" y="{mid + 1}" width="{cell - 2}" height="{cell - 2}" fill="none" stroke="#e00" stroke-width="2"/>'
    )
    side = g * cell
    return Markup(
        f'<svg class="attention" viewBox="0 0 {side} {side}" role="img" aria-label="{escape(title)}"><title>{escape(title)}</title>'
        '<defs><pattern id="hatch" width="6" height="6" patternUnits="userSpaceOnUse" patternTransform="rotate(45)">'
        '<line x1="0" y1="0" x2="0" y2="6" stroke="#bbb" stroke-width="3"/></pattern></defs>'
        f"{''.join(out)}</svg>"
    )


def progress_bar(fraction: float, label: str = "") -> Markup:
    pct = max(0.0, min(1.0, fraction)) * 100
    return Markup(
        f'<div class="bar" role="progressbar" aria-valuenow="{pct:.0f}" aria-valuemin="0" aria-valuemax="100">'
        f'<div style="width:{pct:.1f}%"></div><span>{escape(label or f"{pct:.0f}%")}</span></div>'
    )
