"""The CTS2 scenario simulator (a 2D rebuild of CARLA-CTS2) and its TorchRL environment.

Public API: the action enum, the configuration, the scenario families and scenes, the
batched :class:`Simulator`, the :class:`CTS2Env` TorchRL environment, the intention-image
renderer and the reference agents.
"""

from envs.actions import NUM_ACTIONS, Action
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.control import OracleAgent, ReactiveAgent, pure_pursuit
from envs.render import ImageConfig, IntentionRenderer, render_bev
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
from envs.sim import EVENT_NAMES, REWARD_NAMES, InvalidActionError, Simulator, StepResult
from envs.state import AgentKind, Box, Ego, Exo, Phase, WorldState
from envs.torchrl_env import CTS2Env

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
    "Box",
    "CTS2Env",
    "Ego",
    "Exo",
    "ImageConfig",
    "IntentionRenderer",
    "InvalidActionError",
    "OracleAgent",
    "Phase",
    "ReactiveAgent",
    "Scene",
    "SimConfig",
    "Simulator",
    "StepResult",
    "UnknownSceneError",
    "WorldState",
    "get_family",
    "layout",
    "parse_scene_id",
    "pure_pursuit",
    "render_bev",
    "scene",
    "scenes",
]
