"""Small server-rendered SVG charts: lines on linear or log axes, with ticks and a legend.

Used for the plots that are drawn once and not zoomed (the track, radiosonde profiles and
bias, turbulence spectra): no library and no script, and the page shows them without
JavaScript. Colours come from one palette that keeps contrast on white (WCAG AA, >= 4.5:1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from html import escape

import numpy as np

#: Colours with at least 4.5:1 contrast on white, told apart by hue and by dash.
PALETTE = ("#1f4e9c", "#b3261e", "#1b6e20", "#7a3e9d", "#8a5300", "#00607a")
DASHES = ("", "6 3", "2 3", "8 3 2 3", "1 2", "10 4")


@dataclass
class Line:
    """One series: x and y in data units, a legend label and an optional style."""

    x: np.ndarray
    y: np.ndarray
    label: str
    dash: str | None = None
    width: float = 1.6
    marker: bool = False


@dataclass
class Chart:
    """Axes and lines; ``render`` gives the SVG text."""

    title: str
    xlabel: str
    ylabel: str
    lines: list[Line] = field(default_factory=list)
    xlog: bool = False
    ylog: bool = False
    width: int = 560
    height: int = 360
    equal_aspect: bool = False

    def render(self) -> str:
        return render(self)


def _finite(line: Line, xlog: bool, ylog: bool) -> tuple[np.ndarray, np.ndarray]:
    x, y = np.asarray(line.x, float), np.asarray(line.y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    if xlog:
        ok &= x > 0
    if ylog:
        ok &= y > 0
    return x[ok], y[ok]


def nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    """Round tick values spanning [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo]
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step) * step
    return [first + k * step for k in range(int((hi - first) / step + 1e-9) + 1)]


def log_ticks(lo: float, hi: float) -> list[float]:
    return [10.0 ** k for k in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
            if lo <= 10.0 ** k <= hi] or [lo, hi]


def _fmt(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1e4 or abs(v) < 1e-2:
        return f"{v:.0e}"
    return f"{v:.6g}"


def _span(values: list[np.ndarray], log: bool) -> tuple[float, float]:
    allv = np.concatenate(values) if values else np.array([0.0, 1.0])
    if allv.size == 0:
        allv = np.array([0.0, 1.0])
    lo, hi = float(allv.min()), float(allv.max())
    if log:
        return lo, hi if hi > lo else lo * 10
    if hi == lo:
        lo, hi = lo - 1, hi + 1
    pad = 0.04 * (hi - lo)
    return lo - pad, hi + pad


def render(c: Chart) -> str:
    """The chart as an accessible SVG element (role=img with a title)."""
    ml, mr, mt, mb = 64, 16, 28, 46
    pw, ph = c.width - ml - mr, c.height - mt - mb
    data = [_finite(ln, c.xlog, c.ylog) for ln in c.lines]
    x0, x1 = _span([d[0] for d in data], c.xlog)
    y0, y1 = _span([d[1] for d in data], c.ylog)
    if c.equal_aspect:  # same data units per pixel on both axes (a plan view)
        scale = max((x1 - x0) / pw, (y1 - y0) / ph)
        xm, ym = (x0 + x1) / 2, (y0 + y1) / 2
        x0, x1 = xm - scale * pw / 2, xm + scale * pw / 2
        y0, y1 = ym - scale * ph / 2, ym + scale * ph / 2
    fx = _axis(x0, x1, c.xlog, ml, ml + pw)
    fy = _axis(y0, y1, c.ylog, mt + ph, mt)
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {c.width} {c.height}" '
           f'role="img" aria-label="{escape(c.title)}" class="chart">',
           f"<title>{escape(c.title)}</title>",
           f'<rect x="{ml}" y="{mt}" width="{pw}" height="{ph}" fill="#fff" stroke="#444"/>']
    xt = log_ticks(x0, x1) if c.xlog else nice_ticks(x0, x1)
    yt = log_ticks(y0, y1) if c.ylog else nice_ticks(y0, y1)
    for v in xt:
        px = fx(v)
        out.append(f'<line x1="{px:.1f}" y1="{mt}" x2="{px:.1f}" y2="{mt + ph}" '
                   'stroke="#ddd"/>')
        out.append(f'<text x="{px:.1f}" y="{mt + ph + 16}" text-anchor="middle" '
                   f'font-size="12">{_fmt(v)}</text>')
    for v in yt:
        py = fy(v)
        out.append(f'<line x1="{ml}" y1="{py:.1f}" x2="{ml + pw}" y2="{py:.1f}" '
                   'stroke="#ddd"/>')
        out.append(f'<text x="{ml - 6}" y="{py + 4:.1f}" text-anchor="end" '
                   f'font-size="12">{_fmt(v)}</text>')
    out.append(f'<text x="{ml + pw / 2}" y="{c.height - 8}" text-anchor="middle" '
               f'font-size="13">{escape(c.xlabel)}</text>')
    out.append(f'<text transform="translate(14 {mt + ph / 2}) rotate(-90)" '
               f'text-anchor="middle" font-size="13">{escape(c.ylabel)}</text>')
    out.append(f'<text x="{ml}" y="18" font-size="14" font-weight="bold">'
               f"{escape(c.title)}</text>")
    for k, (ln, (x, y)) in enumerate(zip(c.lines, data, strict=True)):
        colour = PALETTE[k % len(PALETTE)]
        dash = ln.dash if ln.dash is not None else DASHES[k % len(DASHES)]
        pts = " ".join(f"{fx(a):.1f},{fy(b):.1f}" for a, b in zip(x, y, strict=True))
        style = f' stroke-dasharray="{dash}"' if dash else ""
        if ln.marker:
            out.extend(f'<circle cx="{fx(a):.1f}" cy="{fy(b):.1f}" r="2.5" fill="{colour}"/>'
                       for a, b in zip(x, y, strict=True))
        elif pts:
            out.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" '
                       f'stroke-width="{ln.width}"{style}/>')
        ly = mt + 14 + 16 * k
        out.append(f'<line x1="{ml + pw - 150}" y1="{ly - 4}" x2="{ml + pw - 126}" '
                   f'y2="{ly - 4}" stroke="{colour}" stroke-width="2.5"{style}/>')
        out.append(f'<text x="{ml + pw - 120}" y="{ly}" font-size="12">'
                   f"{escape(ln.label)}</text>")
    out.append("</svg>")
    return "\n".join(out)


def _axis(lo: float, hi: float, log: bool, p0: float, p1: float):
    if log:
        a, b = math.log10(lo), math.log10(hi)
        return lambda v: p0 + (math.log10(v) - a) / (b - a) * (p1 - p0)
    return lambda v: p0 + (v - lo) / (hi - lo) * (p1 - p0)
