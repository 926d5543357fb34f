"""Checkpoint round trip and the mismatch / NaN errors (DESIGN.md, "Checkpoints")."""

from __future__ import annotations

import dataclasses
import importlib.resources
import pickle
import re
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

import hyplan.checkpoint as ck
from hyplan.checkpoint import (
    SCHEMA_VERSION,
    CheckpointError,
    CheckpointMismatchError,
    NonFiniteWeightsError,
    code_version,
    config_from_dict,
    load_checkpoint,
    save_checkpoint,
)
from hyplan.models.navppo import HIDDEN_KEY, NavPPOConfig, NavPPOModules, make_navppo

torch.set_num_threads(1)
SMALL = NavPPOConfig(conv_channels=(4, 8, 8), fc_size=16, lstm_hidden=8)


@dataclasses.dataclass(frozen=True)
class _Inner:
    width: int = 3


@dataclasses.dataclass(frozen=True)
class _Outer:
    inner: _Inner = dataclasses.field(default_factory=_Inner)
    sizes: tuple[int, ...] = (1, 2)


def _trained(config: NavPPOConfig) -> tuple[NavPPOModules, torch.optim.Adam, TensorDict]:
    torch.manual_seed(0)
    m = make_navppo(config)
    opt = torch.optim.Adam(m.net.parameters(), lr=1e-3)
    td = TensorDict(
        {
            "intention_image": torch.randint(0, 256, (2, 84, 84, 3)).to(torch.uint8),
            "prev_reward": torch.zeros(2, 1),
            "prev_acc": torch.ones(2, dtype=torch.long),
            "ego": torch.rand(2, 6),
            "is_init": torch.ones(2, 1, dtype=torch.bool),
        },
        [2],
    )
    m.critic(td)["state_value"].sum().backward()
    opt.step()  # populates Adam's moment buffers
    return m, opt, td


def test_round_trip(tmp_path: Path) -> None:
    m, opt, td = _trained(SMALL)
    path = save_checkpoint(
        tmp_path / "sub" / "navppo.pt",
        m.net,
        SMALL,
        kind="navppo/hyplan",
        optimizer=opt,
        counters={"episodes": 12, "updates": 48},
        extra={"note": "unit test"},
    )
    assert path.exists() and not path.with_name(path.name + ".tmp").exists()

    torch.manual_seed(1)
    fresh = make_navppo(SMALL)
    fresh_opt = torch.optim.Adam(fresh.net.parameters(), lr=1e-3)
    ckpt = load_checkpoint(
        path, config=SMALL, kind="navppo/hyplan", model=fresh.net, optimizer=fresh_opt
    )
    assert ckpt.counters == {"episodes": 12, "updates": 48}
    assert ckpt.extra == {"note": "unit test"}
    assert ckpt.schema_version == SCHEMA_VERSION and ckpt.code_version == code_version()
    assert config_from_dict(NavPPOConfig, ckpt.config) == SMALL
    for (k, a), b in zip(m.net.state_dict().items(), fresh.net.state_dict().values()):
        assert torch.equal(a, b), k
    saved_state = opt.state_dict()["state"]
    loaded_state = fresh_opt.state_dict()["state"]
    assert saved_state.keys() == loaded_state.keys()
    for i in saved_state:
        assert torch.equal(saved_state[i]["exp_avg"], loaded_state[i]["exp_avg"])
    torch.testing.assert_close(
        m.critic(td.clone())["state_value"], fresh.critic(td.clone())["state_value"]
    )
    assert td["next", HIDDEN_KEY].shape == (2, 1, 8)


def test_nested_config_from_dict() -> None:
    cfg = _Outer(_Inner(5), (3, 4, 5))
    assert config_from_dict(_Outer, ck.config_to_dict(cfg)) == cfg


def test_mismatched_config_names_the_fields(tmp_path: Path) -> None:
    m, _, _ = _trained(SMALL)
    path = save_checkpoint(tmp_path / "a.pt", m.net, SMALL, kind="navppo/hyplan")
    other = dataclasses.replace(SMALL, lstm_hidden=16, mc_dropout_p=0.25)
    with pytest.raises(CheckpointMismatchError) as err:
        load_checkpoint(path, config=other)
    fields = [d[0] for d in err.value.differences]
    assert fields == ["config.lstm_hidden", "config.mc_dropout_p"]
    assert "config.lstm_hidden: checkpoint has 8, expected 16" in str(err.value)
    with pytest.raises(CheckpointMismatchError, match="kind: checkpoint has 'navppo/hyplan'"):
        load_checkpoint(path, kind="navppo/baseline")
    with pytest.raises(CheckpointMismatchError, match="config_type"):
        load_checkpoint(path, config=_Outer())


def test_other_code_or_schema_version_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    m, _, _ = _trained(SMALL)
    monkeypatch.setattr(ck, "code_version", lambda: "9.9.9")
    path = save_checkpoint(tmp_path / "v.pt", m.net, SMALL, kind="navppo/hyplan")
    monkeypatch.undo()
    msg = re.escape("code_version: checkpoint has '9.9.9'")
    with pytest.raises(CheckpointMismatchError, match=msg):
        load_checkpoint(path, config=SMALL)
    load_checkpoint(path, config=SMALL, allow_version_mismatch=True)  # explicit override

    monkeypatch.setattr(ck, "SCHEMA_VERSION", SCHEMA_VERSION + 1)
    path2 = save_checkpoint(tmp_path / "s.pt", m.net, SMALL, kind="navppo/hyplan")
    monkeypatch.undo()
    with pytest.raises(CheckpointMismatchError, match="schema_version"):
        load_checkpoint(path2, allow_version_mismatch=True)


def test_nan_weights_are_reported_by_name(tmp_path: Path) -> None:
    m, _, _ = _trained(SMALL)
    with torch.no_grad():
        m.net.critic_head.module.linear.bias.fill_(float("nan"))
    path = save_checkpoint(tmp_path / "nan.pt", m.net, SMALL, kind="navppo/hyplan")
    name = "critic_head.module.linear.bias"
    with pytest.raises(NonFiniteWeightsError, match=re.escape(name)) as err:
        load_checkpoint(path, config=SMALL)
    assert err.value.names == ["critic_head.module.linear.bias"]


def test_version_falls_back_when_not_installed(monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.metadata

    def missing(_: str) -> str:
        raise importlib.metadata.PackageNotFoundError("hyplan")

    monkeypatch.setattr(importlib.metadata, "version", missing)
    assert code_version() == "0+unknown"


class _NotPlainData:
    """Pickles as a class reference, which ``weights_only=True`` refuses."""

    def __init__(self) -> None:
        self.weights = [1.0, 2.0]


def _garbage_files(tmp_path: Path) -> dict[str, Path]:
    m, _, _ = _trained(SMALL)
    good = save_checkpoint(tmp_path / "good.pt", m.net, SMALL, kind="navppo/hyplan")
    files = {
        "random bytes": tmp_path / "random.pt",
        "truncated": tmp_path / "truncated.pt",
        "empty": tmp_path / "empty.pt",
        "another pickle": tmp_path / "object.pt",
        "a torch.save of an object": tmp_path / "object_torch.pt",
        "plain data, not a checkpoint": tmp_path / "plain.pt",
        "a checkpoint without its weights": tmp_path / "partial.pt",
    }
    files["random bytes"].write_bytes(bytes(torch.randint(0, 256, (4096,)).to(torch.uint8)))
    files["truncated"].write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    files["empty"].write_bytes(b"")
    files["another pickle"].write_bytes(pickle.dumps(_NotPlainData()))
    torch.save(_NotPlainData(), files["a torch.save of an object"])
    torch.save({"weights": torch.zeros(3)}, files["plain data, not a checkpoint"])
    torch.save({"schema_version": SCHEMA_VERSION, "kind": "navppo/hyplan"},
               files["a checkpoint without its weights"])  # fmt: skip
    return files


def test_garbage_files_raise_a_checkpoint_error_naming_the_file(tmp_path: Path) -> None:
    for what, path in _garbage_files(tmp_path).items():
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(path, config=SMALL)
        msg = str(err.value)
        assert str(path) in msg, what
        assert "weights_only" not in msg, f"{what}: torch's advice leaked: {msg}"
        assert type(err.value) is CheckpointError, what
    assert issubclass(CheckpointMismatchError, CheckpointError)
    assert issubclass(NonFiniteWeightsError, CheckpointError)
    with pytest.raises(FileNotFoundError):
        load_checkpoint(tmp_path / "missing.pt")


@pytest.mark.parametrize("method", ["navppo", "nava2c", "hyplan"])
def test_shipped_checkpoints_are_there_and_load(method: str) -> None:
    """The weights ship with the package: a missing file fails, it is never skipped."""
    path = Path(str(importlib.resources.files("hyplan") / "checkpoints" / f"{method}.pt"))
    assert path.is_file(), f"{path} is missing: the package ships it (docs/training.md)"
    assert path.stat().st_size < 5 * 2**20  # no optimizer state
    ckpt = load_checkpoint(path, config=NavPPOConfig(), kind=f"navppo/{method}",
                           model=make_navppo().net, allow_version_mismatch=True)  # fmt: skip
    assert ckpt.optimizer is None and ckpt.counters["episodes"] > 0
