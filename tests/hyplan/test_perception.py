"""PerceptionTransform: the intention image and steering on CTS2Env, reset per episode."""

from __future__ import annotations

import torch
from torchrl.envs import Compose, InitTracker, TransformedEnv
from torchrl.envs.utils import check_env_specs

from envs.render import EGO_BOX_VALUE, ImageConfig
from envs.scenarios import scenes
from envs.torchrl_env import CTS2Env
from hyplan.perception import (
    FALLBACK_KEY,
    IMAGE_KEY,
    PLANNED_STEER_KEY,
    PerceptionTransform,
)

torch.set_num_threads(1)
SCENE = scenes(["S1"], "train")[0]


def _env(num_scenes: int | None = None) -> tuple[TransformedEnv, PerceptionTransform]:
    t = PerceptionTransform()
    env = TransformedEnv(
        CTS2Env(scene_pool=[SCENE], num_scenes=num_scenes), Compose(InitTracker(), t)
    )
    return env, t


def _step(env: TransformedEnv, td, acc: int = 2):
    td.set("acc", torch.full(env.batch_size, acc, dtype=torch.int64))
    td.set("steer", td[PLANNED_STEER_KEY].clone())
    return env.step(td)["next"]


def test_image_has_the_ego_at_its_pixel_and_the_specs_hold() -> None:
    env, _ = _env()
    td = env.reset()
    img = td[IMAGE_KEY]
    assert img.dtype == torch.uint8 and tuple(img.shape) == (84, 84, 3)
    c = ImageConfig()
    # The ego sits at column size/2, row ego_row_px, heading up: channel 2 is its footprint.
    assert int(img[c.ego_row_px, c.size_px // 2, 2]) == EGO_BOX_VALUE
    assert int(img[2, 2, 2]) == 0  # far from the ego: no ego pixels
    assert td[PLANNED_STEER_KEY].shape == (1,) and torch.isfinite(td[PLANNED_STEER_KEY]).all()
    assert td[FALLBACK_KEY].dtype == torch.bool
    check_env_specs(env)


def test_pipeline_is_reset_per_episode() -> None:
    env, t = _env()
    first = env.reset()
    td = first
    for _ in range(6):  # drive a little: the ego's past path enters the image
        td = _step(env, td)
    assert not torch.equal(td[IMAGE_KEY], first[IMAGE_KEY])
    resets = t.resets
    again = env.reset()
    assert t.resets == resets + 1
    assert len(t.pipelines[0].ego_past) == 1  # the old episode's past is gone
    # A reset image equals the first image of a fresh transform: no state carried over.
    assert torch.equal(again[IMAGE_KEY], first[IMAGE_KEY])
    assert torch.equal(again[PLANNED_STEER_KEY], first[PLANNED_STEER_KEY])


def test_batched_slots_reset_independently() -> None:
    env, t = _env(num_scenes=2)
    td = env.reset()
    first = td[IMAGE_KEY].clone()
    for _ in range(8):
        td = _step(env, td)
    before_img = td[IMAGE_KEY].clone()
    assert not torch.equal(before_img[1], first[1])
    before = t.resets
    td.set("_reset", torch.tensor([[True], [False]]))
    out = env.reset(td)
    assert t.resets == before + 1  # only slot 0's pipeline was reset
    assert len(t.pipelines[0].ego_past) == 1 and len(t.pipelines[1].ego_past) == 9
    assert torch.equal(out[IMAGE_KEY][0], first[0])  # fresh episode in slot 0
    assert torch.equal(out[IMAGE_KEY][1], before_img[1])  # slot 1 untouched
