"""What a recording says about its scene: the parameters behind ``/scene/layout``'s ``scene``.

A file should say what it was without the code that made it: the pedestrian's speed and
crossing distance, the scene's split and index, and its family's geometry (REFERENCE.md
section 1). The field names and types are :data:`hyplan.recording.schemas.SCENE_PARAMS`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from envs import Scene


def scene_parameters(scene: Scene) -> dict[str, Any]:
    """The parameters of ``scene`` as a flat dict of JSON scalars and lists of numbers.

    Fields that do not apply to the family (``turn_radius_m`` without a turn,
    ``oncoming_speed_mps`` without an oncoming car) are left out.
    """
    # Lazy: the rest of hyplan.recording (the reader the viewer uses) needs no envs.
    from envs.scenarios import get_family

    fam = get_family(scene.family)
    out: dict[str, Any] = {
        "scene_id": scene.scene_id,
        "family": scene.family,
        "split": scene.split,
        "index": int(scene.index),
        "ped_speed_mps": float(scene.ped_speed_mps),
        "crossing_distance_m": float(scene.crossing_distance_m),
        "ped_along_m": float(fam.ped_along_m),
        "ped_lateral_m": float(fam.ped_lateral_m),
        "ped_walks_towards_ego": bool(fam.ped_walks_towards_ego),
        "route_length_m": float(fam.route_length_m),
        "straight_m": float(fam.straight_m),
        "after_turn_m": float(fam.after_turn_m),
        "road_left_m": float(fam.road_left_m),
        "road_right_m": float(fam.road_right_m),
        "n_parked": len(fam.parked),
        "parked_along_m": [float(a) for a, _ in fam.parked],
        "parked_lateral_m": [float(lat) for _, lat in fam.parked],
        "building_at_corner": bool(fam.building_at_corner),
        "in_benchmark": bool(fam.in_benchmark),
        "description": fam.description,
    }
    if fam.turn_radius_m is not None:
        out["turn_radius_m"] = float(fam.turn_radius_m)
    if fam.oncoming_speed_mps is not None:
        out["oncoming_speed_mps"] = float(fam.oncoming_speed_mps)
    return out
