"""The shared perception pipeline as a TorchRL transform (paper Alg. 1, Fig. 1; DESIGN.md).

Every learned policy (NavPPO, NavA2C, HyPlan) reads the intention image ``I_t`` and steers
along the hybrid A* path (REFERENCE.md section 7: the learners choose the speed only). In
the TorchRL pipeline both come from :class:`PerceptionTransform`, appended to
``envs.CTS2Env`` after ``InitTracker`` and the LSTM primer. It runs
:class:`planners.pipeline.PerceptionPipeline` on the env's observation (ego state, the
visible exo positions and their history, the layout) and writes

* ``"intention_image"``: ``uint8 [*B, 84, 84, 3]`` HWC, the NavPPO input;
* ``"planned_steer"``: ``float32 [*B, 1]`` rad, pure pursuit on the planned path;
* ``"perception_fallback"``: ``bool [*B, 1]``, the pipeline fell back (route following).

The pipeline is stateful per episode (the kept hybrid A* path and the ego's past path),
so the transform keeps one pipeline per batch slot and resets a slot's pipeline when the
env resets that slot (``"_reset"`` mask; all slots when there is none). The latest
:class:`~planners.pipeline.Perception` of each slot is kept in
:attr:`PerceptionTransform.last` for callers in the same process (recording, tests).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from envs.config import DEFAULT_CONFIG, SimConfig
from envs.render import IntentionRenderer
from envs.scenarios import FAMILIES
from planners.pipeline import Perception, PerceptionPipeline, PipelineConfig

__all__ = [
    "FALLBACK_KEY",
    "EnvObservation",
    "IMAGE_KEY",
    "PLANNED_STEER_KEY",
    "PerceptionTransform",
    "family_of",
]

IMAGE_KEY = "intention_image"  # uint8 [*B, 84, 84, 3]
PLANNED_STEER_KEY = "planned_steer"  # float32 [*B, 1] rad
FALLBACK_KEY = "perception_fallback"  # bool [*B, 1]

_FAMILY_NAMES = list(FAMILIES)


class EnvObservation(NamedTuple):
    """The env tensordict's observation keys as float64 / bool numpy arrays, batch flattened.

    ego ``[b, len(Ego)]``; exo_pos ``[b, N, 2]`` m; exo_visible ``[b, N]``; exo_hist
    ``[b, H, N, 2]`` m; exo_hist_visible ``[b, H, N]``; layout_id ``[b]`` (index into
    ``envs.FAMILIES``). Read by this transform and by :class:`hyplan.agents.policy.AgentPolicy`.
    """

    ego: np.ndarray
    exo_pos: np.ndarray
    exo_visible: np.ndarray
    exo_hist: np.ndarray
    exo_hist_visible: np.ndarray
    layout_id: np.ndarray

    @classmethod
    def of(cls, td: TensorDictBase) -> EnvObservation:
        ego = td["ego"].reshape(-1, td["ego"].shape[-1]).double().cpu().numpy()
        b = ego.shape[0]
        n = td["exo_pos"].shape[-2]
        h = td["exo_hist"].shape[-3]
        return cls(
            ego,
            td["exo_pos"].reshape(b, n, 2).double().cpu().numpy(),
            td["exo_visible"].reshape(b, n).cpu().numpy().astype(bool),
            td["exo_hist"].reshape(b, h, n, 2).double().cpu().numpy(),
            td["exo_hist_visible"].reshape(b, h, n).cpu().numpy().astype(bool),
            td["layout_id"].reshape(b).cpu().numpy(),
        )


def family_of(layout_id: int) -> str:
    """The scenario family of the env's ``layout_id`` (an index into ``envs.FAMILIES``)."""
    return _FAMILY_NAMES[int(layout_id)]


class PerceptionTransform(Transform):
    """Runs the perception pipeline on ``CTS2Env`` observations (see the module docstring).

    Args:
        config: pipeline parameters; the image must be rendered (``render_image=True``).
        sim_config: the simulator's configuration (ego geometry, decision time).
        image_size: side of the intention image (the renderer's ``size_px``).
    """

    def __init__(
        self,
        config: PipelineConfig | None = None,
        sim_config: SimConfig = DEFAULT_CONFIG,
        image_size: int = 84,
    ) -> None:
        super().__init__(in_keys=[], out_keys=[IMAGE_KEY, PLANNED_STEER_KEY, FALLBACK_KEY])
        self.pipeline_config = config or PipelineConfig()
        if not self.pipeline_config.render_image:
            raise ValueError("PerceptionTransform needs render_image=True (NavPPO reads it)")
        self.sim_config = sim_config
        self.image_size = int(image_size)
        self._renderer = IntentionRenderer()  # one raster cache shared by the slots
        self.pipelines: list[PerceptionPipeline] = []
        self.last: list[Perception | None] = []
        self.resets = 0  # slot resets so far (tests count them)

    # -- helpers -----------------------------------------------------------------------
    def _ensure(self, b: int) -> None:
        while len(self.pipelines) < b:
            self.pipelines.append(
                _pipeline(self.pipeline_config, self.sim_config, self._renderer)
            )
            self.last.append(None)

    def _perceive(self, td: TensorDictBase, slots: np.ndarray | None) -> TensorDictBase:
        """Perceive the given slots (all when None); other slots keep their last output."""
        bs = td.batch_size
        ego, pos, vis, hist, hvis, lid = EnvObservation.of(td)
        b = ego.shape[0]
        self._ensure(b)
        todo = range(b) if slots is None else (int(i) for i in slots)
        for i in todo:
            self.last[i] = self.pipelines[i].perceive(
                family_of(lid[i]), ego[i], pos[i], vis[i], hist[i], hvis[i]
            )
        s = self.image_size
        image = np.zeros((b, s, s, 3), np.uint8)
        steer = np.zeros((b, 1), np.float32)
        fallback = np.zeros((b, 1), bool)
        for i in range(b):
            p = self.last[i]
            if p is None:
                continue
            if p.image is not None:
                image[i] = p.image
            steer[i, 0] = p.steer
            fallback[i, 0] = bool(p.fallbacks)
        td.set(IMAGE_KEY, torch.from_numpy(image).reshape(*bs, s, s, 3))
        td.set(PLANNED_STEER_KEY, torch.from_numpy(steer).reshape(*bs, 1))
        td.set(FALLBACK_KEY, torch.from_numpy(fallback).reshape(*bs, 1))
        return td

    # -- Transform hooks ---------------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._perceive(next_tensordict, None)

    def _reset(
        self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        b = int(np.prod(tensordict_reset.batch_size)) if tensordict_reset.batch_dims else 1
        self._ensure(b)
        mask = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(b).cpu().numpy().astype(bool)
        first = all(p is None for p in self.last[:b])
        slots = np.arange(b) if mask is None or first else np.flatnonzero(mask)
        for i in slots:
            self.pipelines[int(i)].reset()
            self.resets += 1
        return self._perceive(tensordict_reset, slots)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        bs = observation_spec.shape
        s = self.image_size
        observation_spec[IMAGE_KEY] = Bounded(
            0, 255, shape=(*bs, s, s, 3), dtype=torch.uint8, device=observation_spec.device
        )
        observation_spec[PLANNED_STEER_KEY] = Unbounded(
            shape=(*bs, 1), dtype=torch.float32, device=observation_spec.device
        )
        observation_spec[FALLBACK_KEY] = Categorical(
            2, shape=(*bs, 1), dtype=torch.bool, device=observation_spec.device
        )
        return observation_spec


def _pipeline(
    config: PipelineConfig, sim_config: SimConfig, renderer: IntentionRenderer
) -> PerceptionPipeline:
    """A pipeline of ``config`` (its predictor's weights registered first, if shipped)."""
    if config.predictor == "autobots":
        from hyplan.models.autobots import register_shipped_predictor

        register_shipped_predictor()
    return PerceptionPipeline(config, sim_config, renderer=renderer)
