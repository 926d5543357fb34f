"""The side panels' text (markdown): a step, the scene's parameters, problem files, a node.

Built from a read :class:`~hyplan.recording.Episode` (or a tree's arrays) alone, without
the server, so the app only assigns the strings to its markdown handles.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from hyplan.recording import Episode, Problem
from viewer import geometry as geo

ACTION_NAMES: tuple[str, ...] = ("DECELERATE", "MAINTAIN", "ACCELERATE")  # envs' Action order


def fmt(value: Any, digits: int = 3) -> str:
    """A value for a panel: bools and ints as they are, floats to ``digits`` significant."""
    if isinstance(value, bool | np.bool_):
        return str(bool(value))
    if isinstance(value, int | np.integer):
        return str(int(value))
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    return "—" if not math.isfinite(v) else f"{v:.{digits}g}"


def step_text(ep: Episode, i: int) -> str:
    """The Step panel: time, ego, action, events, rewards, planner stats (markdown)."""
    s = ep.steps
    acc = int(s.acc[i])
    act = ACTION_NAMES[acc] if 0 <= acc < len(ACTION_NAMES) else str(acc)
    events = [name for name, col in s.events.items() if bool(col[i])]
    lines = [
        f"**Step {i} / {len(s) - 1}** · t = {fmt(s.t_s[i])} s · "
        f"`{ep.method}` `{ep.scene_id}`",
        "",
        f"ego speed {fmt(s.ego['speed'][i])} m/s · steer {fmt(s.ego['steer'][i])} rad",
        f"action **{act}** · steer {fmt(s.steer[i])} rad · exec {fmt(s.exec_ms[i])} ms",
        "",
        "events: " + (", ".join(f"**{e}**" for e in events) if events else "none"),
        "",
        "| reward | value |", "|---|---|",
    ]
    lines += [f"| {name} | {fmt(col[i])} |" for name, col in s.reward.items()
              if name != "total"]
    lines.append(f"| **total** | **{fmt(s.reward['total'][i])}** |")
    if bool(s.has_planner[i]):
        stats = " · ".join(f"{k} {fmt(v[i])}" for k, v in s.planner.items()
                           if np.isfinite(v[i]))
        pi = ", ".join(fmt(p, 2) for p in s.pi[i])
        lines += ["", f"planner: {stats}", f"pi (dec, keep, acc) = [{pi}]"]
    if ep.summary is not None:
        lines += ["", f"episode outcome: **{ep.summary.get('outcome')}**"
                  + (" (near miss)" if ep.summary.get("near_miss") else "")]
    else:
        lines += ["", f"episode incomplete: {ep.recovery.reason}"]
    return "\n".join(lines)


def scene_text(ep: Episode) -> str:
    """The Scene panel: the recorded scene parameters as a table (markdown)."""
    params = ep.scene_params
    length, width = ep.ego_size
    lines = [f"`{ep.scene_id}` · ego {fmt(length)} x {fmt(width)} m", ""]
    if not params:
        return "\n".join([*lines, "This file records no scene parameters."])
    lines += ["| parameter | value |", "|---|---|"]
    for key, value in params.items():
        # 6 digits: the grid's values (48.75 m) shown as they are, not rounded for display.
        shown = (", ".join(fmt(v, 6) for v in value) if isinstance(value, list)
                 else fmt(value, 6))
        lines.append(f"| {key} | {shown or '—'} |")
    return "\n".join(lines)


def problems_text(problems: Sequence[Problem]) -> str:
    """The Episodes panel's list of the files that cannot be replayed or do not count."""
    if not problems:
        return "No problem files."
    lines = [f"**{len(problems)} problem file(s):**"]
    lines += [f"- `{p.file}` ({p.kind}): {p.reason}" for p in problems]
    return "\n".join(lines)


def node_fields(tree: Mapping[str, np.ndarray] | None, node: int) -> dict[str, Any]:
    """All recorded fields of a tree node, plus the bound gap."""
    tree = tree or {}
    out: dict[str, Any] = {}
    for name, arr in tree.items():
        flat = np.asarray(arr).reshape(-1)
        if node < len(flat):
            out[name] = flat[node].item()
    if "action" in out:
        a = int(out["action"])
        out["action"] = ACTION_NAMES[a] if 0 <= a < len(ACTION_NAMES) else a
    if "L" in out and "U" in out:
        out["gap U-L"] = float(out["U"]) - float(out["L"])
    return out


def node_text(node: int, lay: geo.TreeLayout, fields: Mapping[str, Any]) -> str:
    """The Belief tree panel: a node's fields (:func:`node_fields`) as a table."""
    lines = [f"**Node {node}** of {lay.n} (depth {int(lay.depth[node])})", "",
             "| field | value |", "|---|---|"]
    lines += [f"| {k} | {fmt(v)} |" for k, v in fields.items()]
    return "\n".join(lines)


__all__ = ["ACTION_NAMES", "fmt", "node_fields", "node_text", "problems_text", "scene_text",
           "step_text"]
