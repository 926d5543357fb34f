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


NODE_FIELD_ORDER: tuple[str, ...] = (
    "L", "U", "gap U-L", "L_tr", "phi", "mu_cal", "sd_cal", "closed_by_confidence",
    "weight", "n_scenarios", "depth", "action", "obs", "parent", "on_chosen_path", "pruned",
    "blocked")
"""The node panel's rows first (the bounds, then HyPlan's confidence values), others after."""

NODE_FIELD_HELP: dict[str, str] = {
    "L_tr": "hand-made lower bound",
    "phi": "learner's confidence",
    "mu_cal": "critic's calibrated mean",
    "sd_cal": "critic's calibrated std",
    "closed_by_confidence": "closed by the confidence blend",
}
"""Short meanings shown beside the less obvious fields."""

_CRITIC_FIELDS = ("phi", "mu_cal", "sd_cal")


def node_fields(tree: Mapping[str, np.ndarray] | None, node: int) -> dict[str, Any]:
    """All recorded fields of a tree node, plus the bound gap, in :data:`NODE_FIELD_ORDER`.

    Optional arrays (HyPlan's ``L_tr``, ``phi``, ``mu_cal``, ``sd_cal``,
    ``closed_by_confidence``) appear only when the tree records them.
    """
    tree = tree or {}
    found: dict[str, Any] = {}
    for name, arr in tree.items():
        flat = np.asarray(arr).reshape(-1)
        if node < len(flat):
            found[name] = flat[node].item()
    if "action" in found:
        a = int(found["action"])
        found["action"] = ACTION_NAMES[a] if 0 <= a < len(ACTION_NAMES) else a
    if "L" in found and "U" in found:
        found["gap U-L"] = float(found["U"]) - float(found["L"])
    out = {k: found.pop(k) for k in NODE_FIELD_ORDER if k in found}
    out.update(found)
    return out


def node_text(node: int, n_nodes: int, fields: Mapping[str, Any], n_children: int = 0,
              n_hidden: int = 0) -> str:
    """The Belief tree panel: a node's fields (:func:`node_fields`) as a table.

    ``n_children`` / ``n_hidden``: the node's children in the tree and those not drawn.
    """
    depth = fields.get("depth")
    head = f"**Node {node}** of {n_nodes}" + (f" (depth {fmt(depth)})" if depth is not None
                                              else "")
    lines = [head, "", "| field | value |", "|---|---|"]
    for k, v in fields.items():
        shown = fmt(v)
        if k in _CRITIC_FIELDS and shown == "—":
            shown = "— (not evaluated)"
        note = NODE_FIELD_HELP.get(k)
        lines.append(f"| {k} | {shown} |" if note is None else f"| {k} ({note}) | {shown} |")
    if n_children:
        more = (f", {n_hidden} hidden: click the node (or *Expand node*) to show them"
                if n_hidden else "")
        lines += ["", f"{n_children} children{more}"]
    else:
        lines += ["", "no children (a leaf)"]
    return "\n".join(lines)


__all__ = ["ACTION_NAMES", "NODE_FIELD_HELP", "NODE_FIELD_ORDER", "fmt", "node_fields",
           "node_text", "problems_text", "scene_text", "step_text"]
