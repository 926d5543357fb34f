"""The CTS2 scenario simulator (a 2D rebuild of CARLA-CTS2) and its TorchRL environment.

Public API: the action enum, the configuration, the scenario families and scenes, the
batched :class:`Simulator`, where the visibility rule in force can hide a pedestrian
(:func:`hidden_pedestrian_zone`), the :class:`CTS2Env` TorchRL environment (imported on first
use), the intention-image renderer, and the one switch between compiled kernels and numpy
references (:func:`get_backend`, :func:`use_backend`; :mod:`envs.backend`).
"""

from envs.actions import NUM_ACTIONS, Action
from envs.backend import Backend, get_backend, use_backend
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.control import pure_pursuit
from envs.render import ImageConfig, IntentionRenderer
from envs.scenarios import (
    BENCHMARK_FAMILIES,
    FAMILIES,
    SPLITS,
    Scene,
    UnknownSceneError,
    get_family,
    layout,
    parse_scene_id,
    scene,
    scenes,
)
from envs.sim import (
    EVENT_NAMES,
    REWARD_NAMES,
    HiddenZone,
    InvalidActionError,
    Simulator,
    StepResult,
    hidden_pedestrian_zone,
)
from envs.state import AgentKind, Box, Ego, Exo, Phase, WorldState


def __getattr__(name: str) -> object:
    # The TorchRL env loads on first use: the simulator, the recorder's readers and
    # `hyplan metrics` do not pay torch's import (seconds) for it.
    if name == "CTS2Env":
        from envs.torchrl_env import CTS2Env

        return CTS2Env
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


__all__ = [
    "BENCHMARK_FAMILIES",
    "DEFAULT_CONFIG",
    "EVENT_NAMES",
    "FAMILIES",
    "NUM_ACTIONS",
    "REWARD_NAMES",
    "SPLITS",
    "Action",
    "AgentKind",
    "Backend",
    "Box",
    "CTS2Env",
    "Ego",
    "Exo",
    "HiddenZone",
    "ImageConfig",
    "IntentionRenderer",
    "InvalidActionError",
    "Phase",
    "Scene",
    "SimConfig",
    "Simulator",
    "StepResult",
    "UnknownSceneError",
    "WorldState",
    "get_backend",
    "get_family",
    "hidden_pedestrian_zone",
    "layout",
    "parse_scene_id",
    "pure_pursuit",
    "scene",
    "scenes",
    "use_backend",
]
