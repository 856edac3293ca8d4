"""``report.html``: one self-contained page (images embedded) a clinician reads at a glance.

The two radiographs with what was found on them (lung contours, rib masks, anchor
points, lateral borders), the rib cage and lungs from the paper's four views, the
measurements, the lung volumes, the clipped volume as maximum-intensity projections,
the warnings, and for ``validate`` the scores against the CT with one plot per stage.
"""

from __future__ import annotations

import base64
import html
import io
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

MAX_WIDTH_PX = 560
RIB_PALETTE = [(230, 97, 1), (253, 184, 99), (178, 171, 210), (94, 60, 153), (27, 158, 119), (217, 95, 2),
               (117, 112, 179), (231, 41, 138), (102, 166, 30), (230, 171, 2), (166, 118, 29), (31, 120, 180)]
LUNG_RGB = {1: (70, 150, 240), 2: (245, 130, 70)}

STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:24px auto;
max-width:1180px;color:#1d232a;background:#fafbfc;line-height:1.45}
h1{font-size:24px;margin:0 0 4px}
h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid #d8dee4;padding-bottom:4px}
.sub{color:#57606a;margin:0 0 16px} .grid{display:flex;flex-wrap:wrap;gap:14px}
figure{margin:0;background:#fff;border:1px solid #d8dee4;border-radius:6px;padding:8px}
figcaption{font-size:13px;color:#57606a;margin-top:4px;max-width:560px}
table{border-collapse:collapse;font-size:13px;background:#fff}
td,th{border:1px solid #d8dee4;padding:3px 8px;text-align:right}
th{background:#f0f3f6} td:first-child,th:first-child{text-align:left}
.kpi{display:flex;gap:14px;flex-wrap:wrap}
.kpi div{background:#fff;border:1px solid #d8dee4;border-radius:6px;padding:8px 14px}
.kpi b{display:block;font-size:22px}
.warn{background:#fff8c5;border:1px solid #d4a72c;border-radius:6px;padding:8px 14px}
.ok{color:#1a7f37} .miss{color:#cf222e} .tag{font-size:12px;border-radius:10px;padding:1px 8px;background:#eaeef2}
"""


# --- pictures ------------------------------------------------------------------------------

def _grey_rgb(pixels: np.ndarray) -> np.ndarray:
    low, high = np.percentile(pixels, [0.5, 99.5])
    grey = np.clip((pixels - low) / max(high - low, 1e-9), 0, 1)
    return np.repeat((grey * 255).astype(np.uint8)[:, :, None], 3, axis=2)


def _tint(rgb: np.ndarray, mask: np.ndarray, color, alpha: float) -> None:
    rgb[mask] = ((1 - alpha) * rgb[mask] + alpha * np.asarray(color)).astype(np.uint8)


def _scaled(image: Image.Image) -> tuple[Image.Image, float]:
    scale = min(1.0, MAX_WIDTH_PX / image.width)
    if scale < 1.0:
        image = image.resize((round(image.width * scale), round(image.height * scale)), Image.LANCZOS)
    return image, scale


def _dot(draw, row, col, scale, color, radius=4):
    x, y = (col + 0.5) * scale, (row + 0.5) * scale
    draw.ellipse([x - radius, y - radius, x + radius, y + radius], outline=color, width=2)


def pa_overlay(result) -> Image.Image:
    """The PA image with rib masks tinted, lung contours, rib anchor points and seeds."""
    rgb = _grey_rgb(result.pa.pixels)
    for index, (_, mask) in enumerate(sorted(result.rib_masks.items())):
        _tint(rgb, mask, RIB_PALETTE[index % len(RIB_PALETTE)], 0.35)
    image, scale = _scaled(Image.fromarray(rgb))
    draw = ImageDraw.Draw(image)
    for side, vertices in result.lung_contours_px.items():
        colour = LUNG_RGB[1 if side == "left" else 2]
        xy = [((c + 0.5) * scale, (r + 0.5) * scale) for r, c in np.asarray(vertices)]
        if len(xy) > 2:
            draw.line(xy + [xy[0]], fill=colour, width=2)
    if result.measurements is not None:
        for rib in result.measurements.ribs.values():
            _dot(draw, *rib.outermost_px, scale, (255, 255, 0))
            _dot(draw, *rib.innermost_posterior_px, scale, (0, 255, 255))
    for row, col in result.rib_seeds.values():
        _dot(draw, row, col, scale, (255, 0, 255), 2)
    return image


def lateral_overlay(result) -> Image.Image:
    """The lateral image with the border points and the rear/front B-spline borders."""
    image, scale = _scaled(Image.fromarray(_grey_rgb(result.lateral.pixels)))
    draw = ImageDraw.Draw(image)
    for name, colour in (("rear", (255, 200, 0)), ("front", (0, 220, 255))):
        curve = result.borders.get(name)
        if curve is not None:
            draw.line([((c + 0.5) * scale, (r + 0.5) * scale) for r, c in zip(curve.rows, curve.cols)],
                      fill=colour, width=2)
    for label, (row, col) in result.lateral_points.items():
        _dot(draw, row, col, scale, (255, 80, 80) if label.startswith("P") else (80, 255, 120))
    return image


def volume_projections(volume: np.ndarray) -> Image.Image:
    """Coronal and sagittal maximum-intensity projections of a frame volume side by side."""
    coronal, sagittal = volume.max(axis=2), volume.max(axis=1)
    high = max(float(np.percentile(volume[volume > 0], 99.5)) if (volume > 0).any() else 1.0, 1e-9)
    tiles = [Image.fromarray((np.clip(p / high, 0, 1) * 255).astype(np.uint8)) for p in (coronal, sagittal)]
    canvas = Image.new("L", (tiles[0].width + tiles[1].width + 8, max(t.height for t in tiles)), 0)
    canvas.paste(tiles[0], (0, 0))
    canvas.paste(tiles[1], (tiles[0].width + 8, 0))
    return _scaled(canvas.convert("RGB"))[0]


def _img(image_or_png, alt: str) -> str:
    if isinstance(image_or_png, Image.Image):
        buffer = io.BytesIO()
        image_or_png.save(buffer, format="PNG", optimize=True)
        data = buffer.getvalue()
    else:
        data = image_or_png
    return f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def _figure(content: str, caption: str) -> str:
    return f"<figure>{content}<figcaption>{caption}</figcaption></figure>"


# --- tables and plots -------------------------------------------------------------------------

def _table(header, rows) -> str:
    """An HTML table; ``header`` cells are trusted markup (ours), cells are already escaped."""
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _fmt(value, digits=1) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}" if np.isfinite(value) else "–"
    return html.escape(str(value))


def bar_plot(title: str, values: dict, target=None, higher_is_better=True, unit="") -> str:
    """A small inline SVG bar chart of ``{label: value}`` with a dashed target line."""
    width, bar_h, gap, left = 460, 16, 6, 150
    items = [(k, float(v)) for k, v in values.items() if v is not None and np.isfinite(v)]
    height = 28 + len(items) * (bar_h + gap)
    top = max([v for _, v in items] + [target or 0.0, 1e-9]) * 1.1
    parts = [f'<svg width="{width}" height="{height}" xmlns="http://www.w3.org/2000/svg" font-size="11">',
             f'<text x="0" y="12" font-weight="bold">{html.escape(title)}</text>']
    for n, (label, value) in enumerate(items):
        y = 22 + n * (bar_h + gap)
        w = (width - left - 60) * value / top
        good = target is None or (value >= target if higher_is_better else value <= target)
        parts.append(f'<text x="0" y="{y + 12}">{html.escape(label)}</text>')
        parts.append(f'<rect x="{left}" y="{y}" width="{w:.1f}" height="{bar_h}" '
                     f'fill="{"#2da44e" if good else "#cf222e"}" opacity="0.8"/>')
        parts.append(f'<text x="{left + w + 4:.1f}" y="{y + 12}">{value:.3g}{unit}</text>')
    if target is not None:
        x = left + (width - left - 60) * target / top
        parts.append(f'<line x1="{x:.1f}" x2="{x:.1f}" y1="18" y2="{height}" stroke="#1d232a" stroke-dasharray="4 3"/>')
        parts.append(f'<text x="{x + 3:.1f}" y="{height - 2}" fill="#57606a">target {target:g}{unit}</text>')
    parts.append("</svg>")
    return "".join(parts)


# --- the page ----------------------------------------------------------------------------------

def _measurement_rows(measurements) -> list:
    """One row per rib number: S_r and R (mm) of the left and the right rib."""
    from .ribs import parse_rib_name

    s = measurements.spacing_mm
    by_number = {}
    for name, rib in measurements.ribs.items():
        side, number = parse_rib_name(name)
        by_number.setdefault(number, {})[side] = rib
    rows = []
    for number in sorted(by_number):
        row = [str(number)]
        for side in ("left", "right"):
            rib = by_number[number].get(side)
            row += [_fmt(rib.bone_radius_px * s), _fmt(rib.rib_radius_px * s)] if rib else ["–", "–"]
        rows.append(row)
    return rows


def _render_section(result) -> str:
    ribs = result.rib_cage.merged() if result.rib_cage is not None else None
    lungs = result.lungs.merged() if result.lungs is not None else None
    try:
        from .render import render_models

        images = render_models(ribs, lungs, size=(260, 320))
    except Exception as exc:  # no OpenGL here: say so, keep the rest of the report
        return f'<p class="warn">The 3D views could not be rendered on this machine: {html.escape(str(exc))}</p>'
    figures = "".join(_figure(_img(png, name), name) for name, png in images.items())
    return f'<div class="grid">{figures}</div>'


def build_report(result, metrics: dict | None = None, title: str = "Rib cage and lungs from two radiographs") -> str:
    """The report's HTML text for a ``pipeline.Reconstruction`` (and ``validate`` metrics)."""
    names = [html.escape(Path(str(image.source)).name) for image in (result.pa, result.lateral)]
    sources = f"PA {names[0]} · lateral {names[1]}"
    sections = [f"<h1>{html.escape(title)}</h1>",
                f'<p class="sub">{sources} · image frame {result.frame.spacing_mm:g} mm · '
                f"{time.strftime('%Y-%m-%d %H:%M')}</p>"]
    kpis = []
    if result.lungs is not None:
        for side in ("left", "right"):
            if side in result.lungs.volumes_ml:
                kpis.append(f"<div>{side.capitalize()} lung<b>{result.lungs.volumes_ml[side]:.0f} mL</b></div>")
    if result.measurements is not None and result.measurements.spacings_px:
        kpis.append(f"<div>Mean rib spacing r&#772;<b>{result.measurements.rbar_mm:.1f} mm</b></div>")
    if result.rib_cage is not None:
        kpis.append(f"<div>Ribs in 3D<b>{len(result.rib_cage.meshes)}</b></div>")
    kpis.append(f"<div>Time<b>{sum(result.timings_s.values()):.1f} s</b></div>")
    sections.append(f'<div class="kpi">{"".join(kpis)}</div>')
    automatic = [stage for stage, source in result.sources.items() if source == "automatic"]
    if automatic:
        sections.append(f'<p><span class="tag">automatic</span> {html.escape(", ".join(automatic))} '
                        "were found automatically; check them, and correct them where needed "
                        "(--lung-mask-pa, --rib-masks, --rib-seeds, --lateral-points).</p>")
    if result.warnings:
        items = "".join(f"<li>{html.escape(w)}</li>" for w in result.warnings)
        sections.append(f'<div class="warn"><b>Warnings</b><ul>{items}</ul></div>')
    sections.append("<h2>The radiographs</h2>")
    sections.append('<div class="grid">' + _figure(
        _img(pa_overlay(result), "PA"),
        "PA: lung fields (blue = patient's left, orange = right), rib masks (tinted), each rib's lateral-most "
        "point (yellow) and innermost posterior point (cyan), rib seeds (magenta).") + _figure(
        _img(lateral_overlay(result), "lateral"),
        "Lateral: rear border points P<i>n</i> (red) and front points A (green), with the B-spline rear "
        "(yellow) and front (cyan) borders.") + "</div>")
    if result.rib_cage is not None or result.lungs is not None:
        sections.append("<h2>Rib cage and lungs in 3D</h2>" + _render_section(result))
    if result.measurements is not None:
        skipped = "".join(f"<li>{html.escape(name)}: {html.escape(reason)}</li>"
                          for name, reason in result.measurements.skipped.items())
        sections.append("<h2>Rib measurements</h2>" + _table(
            ["rib", "left S<sub>r</sub> (mm)", "left R (mm)", "right S<sub>r</sub> (mm)", "right R (mm)"],
            _measurement_rows(result.measurements))
            + "<p class=\"sub\">S<sub>r</sub>: bone radius (half the rib's height at its lateral-most point); "
            "R: rib radius (from the posterior end near the spine to the lateral arc).</p>"
            + (f"<p>Left out:</p><ul>{skipped}</ul>" if skipped else ""))
    if result.volume_clipped is not None:
        sections.append("<h2>Volume clipped to the lungs</h2>" + _figure(
            _img(volume_projections(result.volume_clipped), "clipped volume"),
            "Maximum-intensity projections of the two-view reconstruction inside the lungs: coronal (left), "
            "sagittal (right). An approximation from two views, not a CT."))
    if metrics:
        sections.append(metrics_section(metrics))
    sections.append("<h2>Timings</h2>" + _table(["stage", "s"], [[k, _fmt(v, 2)] for k, v in result.timings_s.items()]))
    body = "\n".join(sections)
    return (f'<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{STYLE}</style></head><body>{body}</body></html>")


def metrics_section(metrics: dict) -> str:
    """Scores against the CT: a table of every figure with its target and one plot per stage."""
    rows, plots = [], []
    for stage, entry in metrics.items():
        for name, value in entry.get("scores", {}).items():
            target = entry.get("targets", {}).get(name)
            verdict = ""
            if target is not None and isinstance(value, (int, float)):
                op, limit = target
                met = value >= limit if op == ">=" else value <= limit
                word = "met" if met else "missed"
                verdict = f'<span class="{"ok" if met else "miss"}">{word} ({op} {limit:g})</span>'
            rows.append([html.escape(stage), html.escape(name), _fmt(value, 3), verdict])
        if entry.get("plot"):
            plot = entry["plot"]
            plots.append(bar_plot(plot["title"], plot["values"], plot.get("target"),
                                  plot.get("higher_is_better", True), plot.get("unit", "")))
    return ("<h2>Scores against the CT</h2>" + _table(["stage", "score", "value", "target"], rows)
            + f'<div class="grid">{"".join(f"<figure>{p}</figure>" for p in plots)}</div>')


def write_report(path, result, metrics: dict | None = None) -> None:
    with open(path, "w", encoding="utf-8") as handle:
        handle.write(build_report(result, metrics))
