"""The legend: every colour and mark the scene and the belief tree use, as GUI HTML.

:func:`legend_entries` lists them from the drawing modules' own constants (one fact, one
place: a colour changed there changes here), :func:`legend_html` renders them with a small
inline-SVG swatch each. The tree's entries are left out for an episode without trees.
"""

from __future__ import annotations

import html
from collections.abc import Sequence
from dataclasses import dataclass

from viewer import geometry as geo
from viewer import scene_view as sv
from viewer import tree_view as tv

RGB = tuple[int, int, int]

MARKS: tuple[str, ...] = ("fill", "faded", "line", "fan", "disc", "scale", "cross", "square",
                          "diamond", "chevron")
"""Swatch shapes: a filled square, a faded one, a line, a translucent fan, a disc, the
colour scale bar, and the tree's outline marks."""


@dataclass(frozen=True)
class LegendEntry:
    """One legend row: ``group`` ("scene" or "tree"), its text, colour and swatch shape."""

    group: str
    label: str
    rgb: RGB
    mark: str


_SCALE_TEXT: dict[str, str] = {
    tv.COLOR_MODES[0]: "node colour: bound gap U-L, small (blue) → large (red) in this tree",
    tv.COLOR_MODES[1]: "node colour: value (L+U)/2, low (blue) → high (red) in this tree",
    tv.COLOR_MODES[2]: "node colour: confidence phi, 0 (blue) → 0.5 (yellow) → 1 (red)",
}


def legend_entries(layout_kinds: Sequence[str] = geo.KIND_NAMES_DEFAULT, has_tree: bool = True,
                   color_mode: str = tv.COLOR_MODES[0],
                   has_paths: bool = True) -> list[LegendEntry]:  # fmt: skip
    """The legend's rows: the drawn layout kinds, the scene's objects (the path lines only
    when the episode recorded paths), then the tree's."""
    rows = [LegendEntry("scene", f"{name.lower().replace('_', ' ')}",
                        geo.KIND_STYLE.get(name, geo.FALLBACK_STYLE)[0], "fill")
            for name in dict.fromkeys(k.upper() for k in layout_kinds)]
    rows += [
        LegendEntry("scene", "ego vehicle", sv.EGO_RGB, "fill"),
        LegendEntry("scene", "pedestrian / car, visible to the ego", sv.EXO_RGB, "fill"),
        LegendEntry("scene", "pedestrian / car, occluded (faded)", sv.EXO_HIDDEN_RGB, "faded"),
        LegendEntry("scene", "line of sight to a visible agent", sv.SIGHT_RGB, "line"),
        LegendEntry("scene", "sensor range (fan)", sv.FAN_RGB, "fan"),
        LegendEntry("scene", "route", sv.ROUTE_RGB, "line"),
        LegendEntry("scene", "goal", sv.GOAL_RGB, "disc"),
    ]
    if has_paths:
        rows += [
            LegendEntry("scene", "planned ego path", sv.PLAN_RGB, "line"),
            LegendEntry("scene", "predicted agent paths", sv.PRED_RGB, "line"),
        ]
    if has_tree:
        rows += [
            LegendEntry("tree", _SCALE_TEXT.get(color_mode, color_mode), (0, 0, 0), "scale"),
            LegendEntry("tree", "node without that value (phi: not evaluated by the critic)",
                        (128, 128, 128), "fill"),
            LegendEntry("tree", "tree edge", tv.EDGE_RGB, "line"),
            LegendEntry("tree", "chosen action path", tv.CHOSEN_RGB, "line"),
            LegendEntry("tree", "pruned (gap closed, not expanded)", tv.PRUNED_RGB, "cross"),
            LegendEntry("tree", "blocked", tv.BLOCKED_RGB, "square"),
            LegendEntry("tree", "closed by confidence: L = (1-phi) L_tr + phi U closed the gap",
                        tv.CONFIDENCE_RGB, "diamond"),
            LegendEntry("tree", "has hidden children: click the node to expand",
                        tv.COLLAPSED_RGB, "chevron"),
            LegendEntry("tree", "selected node", tv.SELECTED_RGB, "square"),
        ]
    return rows


def _css(rgb: RGB) -> str:
    return f"rgb({rgb[0]},{rgb[1]},{rgb[2]})"


def swatch_svg(entry: LegendEntry) -> str:
    """A 28 x 14 px inline SVG of the entry's mark in its colour."""
    c = _css(entry.rgb)
    stroke = f'fill="none" stroke="{c}" stroke-width="2"'
    body = {
        "fill": f'<rect x="7" y="1" width="12" height="12" fill="{c}"/>',
        "faded": f'<rect x="7" y="1" width="12" height="12" fill="{c}" opacity="0.35"/>',
        "line": f'<line x1="1" y1="7" x2="27" y2="7" stroke="{c}" stroke-width="3"/>',
        "fan": f'<path d="M2 13 L26 1 L26 13 Z" fill="{c}" opacity="0.35"/>',
        "disc": f'<circle cx="13" cy="7" r="6" fill="{c}"/>',
        "cross": f'<path d="M7 1 L19 13 M7 13 L19 1" {stroke}/>',
        "square": f'<rect x="7" y="1" width="12" height="12" {stroke}/>',
        "diamond": f'<path d="M13 0 L20 7 L13 14 L6 7 Z" {stroke}/>',
        "chevron": f'<path d="M9 2 L17 7 L9 12" {stroke}/>',
    }.get(entry.mark)
    if body is None:  # the colour scale: the colormap's stops, left to right
        stops = geo.colormap([0.0, 0.5, 1.0])
        body = ('<defs><linearGradient id="hyplan-scale">'
                + "".join(f'<stop offset="{o}" stop-color="{_css(tuple(int(v) for v in s))}"/>'
                          for o, s in zip(("0", "0.5", "1"), stops, strict=True))
                + '</linearGradient></defs><rect x="1" y="2" width="26" height="10" '
                'fill="url(#hyplan-scale)"/>')
    return (f'<svg width="28" height="14" viewBox="0 0 28 14" '
            f'style="flex:none;margin-right:6px">{body}</svg>')


def legend_html(entries: Sequence[LegendEntry]) -> str:
    """The entries as an HTML block, the scene's first, each group under a heading."""
    parts = ['<div style="font-size:0.8em;line-height:1.35">']
    for group, title in (("scene", "Scene"), ("tree", "Belief tree")):
        rows = [e for e in entries if e.group == group]
        if not rows:
            continue
        parts.append(f'<div style="font-weight:600;margin:4px 0 2px">{title}</div>')
        parts += [f'<div style="display:flex;align-items:center;margin:1px 0">'
                  f"{swatch_svg(e)}<span>{html.escape(e.label)}</span></div>" for e in rows]
    parts.append("</div>")
    return "".join(parts)


__all__ = ["MARKS", "LegendEntry", "legend_entries", "legend_html", "swatch_svg"]
