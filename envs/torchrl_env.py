"""``CTS2Env``: the batched simulator as a TorchRL ``EnvBase`` (DESIGN.md, "Env").

The env steps ``B`` scenes (``batch_size=[B]``, or ``[]`` for one scene) drawn from a pool
of benchmark scenes, in order or shuffled with the env's seed. Its observation carries the
ego state, the exo positions with a visibility mask and a short history, the scene's static
layout id, the previous reward and action, and, under their own keys, the named reward
components and the event flags, so that a recorder needs nothing else.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.actions import NUM_ACTIONS, Action
from envs.config import DEFAULT_CONFIG, SimConfig
from envs.scenarios import FAMILIES, Scene, parse_scene_id, scenes
from envs.sim import EVENT_NAMES, REWARD_NAMES, InvalidActionError, Observation, Simulator
from envs.state import Ego, WorldState


def _as_scene(s: str | Scene) -> Scene:
    return parse_scene_id(s) if isinstance(s, str) else s


class CTS2Env(EnvBase):
    """The CTS2 benchmark as a TorchRL environment.

    Args:
        scene_pool: scene ids or :class:`Scene` objects to draw from; by default all scenes of
            ``split`` for ``families``.
        split, families: used when ``scene_pool`` is None.
        num_scenes: ``B`` scenes stepped together (``batch_size=[B]``); None for ``[]``.
        shuffle: draw scenes at random (seeded by :meth:`set_seed`) instead of in order.
        config: the simulator configuration.
        seed: seed for the scene order.

    A reset tensordict may carry ``scene_index`` (index into the pool) to choose scenes.
    """

    def __init__(
        self,
        scene_pool: Sequence[str | Scene] | None = None,
        split: str = "train",
        families: str | list[str] | None = None,
        num_scenes: int | None = None,
        shuffle: bool = False,
        config: SimConfig = DEFAULT_CONFIG,
        seed: int | None = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        if num_scenes is not None and int(num_scenes) < 1:
            raise ValueError(f"num_scenes must be >= 1 or None, got {num_scenes}")
        batch = () if num_scenes is None else (int(num_scenes),)
        super().__init__(device=device, batch_size=torch.Size(batch))
        self.sim = Simulator(config)
        self.config = config
        pool = (
            [_as_scene(s) for s in scene_pool]
            if scene_pool is not None
            else scenes(families, split)
        )
        if not pool:
            raise ValueError("the scene pool is empty")
        self.scene_pool: list[Scene] = pool
        self.shuffle = shuffle
        self._b = batch[0] if batch else 1
        self._cursor = 0
        self._rng = np.random.default_rng(seed)
        self._world: WorldState | None = None
        self._slot_scene = np.zeros(self._b, np.int64)
        n, h = config.max_exo, config.perception.history_len
        self._hist = np.zeros((self._b, h, n, 2), np.float32)
        self._hist_vis = np.zeros((self._b, h, n), bool)
        self._make_specs()
        if seed is not None:
            self.set_seed(seed)

    # -- specs -------------------------------------------------------------------------
    def _make_specs(self) -> None:
        bs = self.batch_size
        cfg = self.config
        n, h = cfg.max_exo, cfg.perception.history_len
        f32 = torch.float32
        self.observation_spec = Composite(
            ego=Unbounded(shape=(*bs, len(Ego)), dtype=f32),
            exo_pos=Unbounded(shape=(*bs, n, 2), dtype=f32),
            exo_visible=Categorical(2, shape=(*bs, n), dtype=torch.bool),
            exo_kind=Bounded(low=-1, high=1, shape=(*bs, n), dtype=torch.int64),
            exo_size=Unbounded(shape=(*bs, n, 2), dtype=f32),
            exo_hist=Unbounded(shape=(*bs, h, n, 2), dtype=f32),
            exo_hist_visible=Categorical(2, shape=(*bs, h, n), dtype=torch.bool),
            layout_id=Categorical(len(FAMILIES), shape=bs, dtype=torch.int64),
            scene_index=Unbounded(shape=bs, dtype=torch.int64),
            prev_reward=Unbounded(shape=(*bs, 1), dtype=f32),
            prev_acc=Categorical(NUM_ACTIONS, shape=bs, dtype=torch.int64),
            time_s=Unbounded(shape=(*bs, 1), dtype=f32),
            reward_components=Composite(
                {k: Unbounded(shape=(*bs, 1), dtype=f32) for k in REWARD_NAMES}, shape=bs
            ),
            events=Composite(
                {k: Categorical(2, shape=(*bs, 1), dtype=torch.bool) for k in EVENT_NAMES},
                shape=bs,
            ),
            shape=bs,
        )
        m = cfg.ego.max_steer_rad
        self.action_spec = Composite(
            acc=Categorical(NUM_ACTIONS, shape=bs, dtype=torch.int64),
            steer=Bounded(low=-m, high=m, shape=(*bs, 1), dtype=f32),
            shape=bs,
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=f32)
        self.done_spec = Composite(
            {
                k: Categorical(2, shape=(*bs, 1), dtype=torch.bool)
                for k in ("done", "terminated", "truncated")
            },
            shape=bs,
        )

    # -- TorchRL hooks -----------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._cursor = 0

    def _next_scenes(self, k: int) -> np.ndarray:
        if self.shuffle:
            return self._rng.integers(0, len(self.scene_pool), size=k)
        idx = (self._cursor + np.arange(k)) % len(self.scene_pool)
        self._cursor = int((self._cursor + k) % len(self.scene_pool))
        return idx

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = np.ones(self._b, bool)
        if tensordict is not None and "_reset" in tensordict and self._world is not None:
            mask = tensordict["_reset"].reshape(self._b).cpu().numpy().astype(bool)
        chosen = None
        if tensordict is not None and "scene_index" in tensordict:
            chosen = tensordict["scene_index"].reshape(self._b).cpu().numpy()
            if ((chosen < 0) | (chosen >= len(self.scene_pool))).any():
                raise ValueError(f"scene_index out of range: allowed 0..{len(self.scene_pool) - 1}")
        slots = np.flatnonzero(mask)
        idx = chosen[slots] if chosen is not None else self._next_scenes(len(slots))
        fresh = self.sim.reset([self.scene_pool[int(i)] for i in idx])
        if self._world is None or mask.all():
            self._world = fresh  # the first reset resets every slot
        else:
            w = self._world
            for name in w.__dataclass_fields__:
                # New arrays: earlier states share their static arrays with this one.
                arr = getattr(w, name).copy()
                arr[slots] = getattr(fresh, name)
                setattr(w, name, arr)
        self._slot_scene[slots] = idx
        obs = self.sim.observe(self._world)
        self._hist[slots] = 0.0
        self._hist_vis[slots] = False
        self._push_history(obs, slots)
        zeros = np.zeros(self._b)
        comps = {k: zeros for k in REWARD_NAMES}
        events = {k: np.zeros(self._b, bool) for k in EVENT_NAMES}
        self._prev_reward = np.zeros(self._b)
        self._prev_acc = np.full(self._b, int(Action.MAINTAIN))
        return self._pack(obs, comps, events, None, None, None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        assert self._world is not None, "reset() first"
        try:
            acc_t = tensordict["acc"]
            steer_t = tensordict["steer"]
        except KeyError as e:
            raise InvalidActionError(
                f"missing action key {e}; expected 'acc' and 'steer'"
            ) from None
        if acc_t.is_floating_point():
            raise InvalidActionError(
                f"acc must be an integer action index, got dtype {acc_t.dtype}; allowed: "
                + ", ".join(f"{a.value}={a.name}" for a in Action)
            )
        if tuple(steer_t.shape) != (*self.batch_size, 1) or tuple(acc_t.shape) != tuple(
            self.batch_size
        ):
            raise InvalidActionError(
                f"acc must have shape {tuple(self.batch_size)} and steer "
                f"{(*self.batch_size, 1)}; got {tuple(acc_t.shape)} and {tuple(steer_t.shape)}"
            )
        acc = acc_t.reshape(self._b).cpu().numpy()
        steer = steer_t.reshape(self._b).cpu().numpy().astype(np.float64)
        res = self.sim.step(self._world, acc, steer)
        self._world = res.state
        obs = self.sim.observe(self._world)
        self._push_history(obs, np.arange(self._b))
        # The next decision's "previous" reward and action are the ones of this step.
        self._prev_reward = res.reward
        self._prev_acc = acc.astype(np.int64)
        return self._pack(
            obs, res.components, res.events, res.reward, res.terminated, res.truncated
        )

    # -- helpers -----------------------------------------------------------------------
    @property
    def world(self) -> WorldState:
        """The privileged world state (for the oracle and for recording)."""
        assert self._world is not None, "reset() first"
        return self._world

    def current_scenes(self) -> list[Scene]:
        return [self.scene_pool[int(i)] for i in self._slot_scene]

    def _push_history(self, obs: Observation, slots: np.ndarray) -> None:
        self._hist[slots] = np.roll(self._hist[slots], -1, axis=1)
        self._hist_vis[slots] = np.roll(self._hist_vis[slots], -1, axis=1)
        self._hist[slots, -1] = obs.exo_pos[slots]
        self._hist_vis[slots, -1] = obs.visible[slots]

    def _pack(
        self,
        obs: Observation,
        components: dict[str, np.ndarray],
        events: dict[str, np.ndarray],
        reward: np.ndarray | None,
        terminated: np.ndarray | None,
        truncated: np.ndarray | None,
    ) -> TensorDictBase:
        w = self._world
        assert w is not None
        bs = self.batch_size

        def t(x: np.ndarray, dtype: torch.dtype, tail: tuple[int, ...] = ()) -> torch.Tensor:
            # Copy: the env mutates its arrays in place, earlier tensordicts must not change.
            return torch.tensor(np.asarray(x)).to(dtype).reshape((*bs, *tail))

        f32 = torch.float32
        n, h = self.config.max_exo, self.config.perception.history_len
        data = {
            "ego": t(w.ego, f32, (len(Ego),)),
            "exo_pos": t(obs.exo_pos, f32, (n, 2)),
            "exo_visible": t(obs.visible, torch.bool, (n,)),
            "exo_kind": t(obs.exo_kind, torch.int64, (n,)),
            "exo_size": t(obs.exo_size, f32, (n, 2)),
            "exo_hist": t(self._hist, f32, (h, n, 2)),
            "exo_hist_visible": t(self._hist_vis, torch.bool, (h, n)),
            "layout_id": t(w.layout_id, torch.int64),
            "scene_index": t(self._slot_scene, torch.int64),
            "prev_reward": t(self._prev_reward, f32, (1,)),
            "prev_acc": t(self._prev_acc, torch.int64),
            "time_s": t(w.time_s, f32, (1,)),
            "reward_components": TensorDict(
                {k: t(v, f32, (1,)) for k, v in components.items()}, batch_size=bs
            ),
            "events": TensorDict(
                {k: t(v, torch.bool, (1,)) for k, v in events.items()}, batch_size=bs
            ),
        }
        if reward is None:
            done = np.zeros(self._b, bool)
            data.update(
                done=t(done, torch.bool, (1,)),
                terminated=t(done, torch.bool, (1,)),
                truncated=t(done, torch.bool, (1,)),
            )
        else:
            assert terminated is not None and truncated is not None
            data.update(
                reward=t(reward, f32, (1,)),
                done=t(terminated | truncated | w.done, torch.bool, (1,)),
                terminated=t(terminated, torch.bool, (1,)),
                truncated=t(truncated, torch.bool, (1,)),
            )
        return TensorDict(data, batch_size=bs, device=self.device)
