"""The shipped AutoBots predictor: loading its checkpoint (the model:
:mod:`planners.path.autobots`).

``planners`` does not import ``hyplan`` (DESIGN.md's one-way arrows), so the checkpoint
format and the shipped file live here. :func:`register_shipped_predictor` registers the
name ``"autobots"`` with :func:`planners.path.prediction.register_predictor`, which is how
``PipelineConfig(predictor="autobots")`` finds it; the agents and the perception transform
call it where their config names that predictor.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from calibration.store import major_minor
from hyplan.checkpoint import CheckpointMismatchError, code_version, load_checkpoint
from planners.path.autobots import AUTOBOTS_KIND, AutobotsConfig, AutobotsModel, AutobotsPredictor
from planners.path.prediction import register_predictor

__all__ = ["SHIPPED_CHECKPOINT", "load_autobots", "register_shipped_predictor",
           "shipped_predictor"]  # fmt: skip

SHIPPED_CHECKPOINT = Path(__file__).resolve().parents[1] / "checkpoints" / "autobots.pt"
"""The trained weights shipped with the package (``hyplan train --method autobots``)."""


def load_autobots(
    path: str | Path | None = None, config: AutobotsConfig | None = None
) -> AutobotsModel:
    """The trained :class:`AutobotsModel` of a checkpoint, in evaluation mode.

    Args:
        path: the checkpoint (default: :data:`SHIPPED_CHECKPOINT`).
        config: the expected config (default: ``AutobotsConfig()``); every field must match.

    Raises:
        FileNotFoundError: no file at ``path`` (the message names it and the training command).
        hyplan.checkpoint.CheckpointMismatchError: another config (version), kind or schema;
            the message names the file and each difference.
    """
    path = Path(path) if path is not None else SHIPPED_CHECKPOINT
    if not path.exists():
        raise FileNotFoundError(f"no AutoBots checkpoint {path}; train one with "
                                "`hyplan train --method autobots`")  # fmt: skip
    cfg = config or AutobotsConfig()
    model = AutobotsModel(cfg)
    ckpt = load_checkpoint(path, config=cfg, kind=AUTOBOTS_KIND, model=model,
                           allow_version_mismatch=True)  # fmt: skip
    running = code_version()
    if major_minor(ckpt.code_version) != major_minor(running):  # as the shipped NavPPOs
        raise CheckpointMismatchError(
            path, [("code_version (major.minor)", ckpt.code_version, running)]
        )
    return model.eval()


@cache
def shipped_predictor() -> AutobotsPredictor:
    """The predictor of the shipped checkpoint, loaded once per process."""
    return AutobotsPredictor(load_autobots())


def register_shipped_predictor() -> None:
    """Register ``"autobots"`` (the shipped checkpoint, loaded on first use) for
    ``PipelineConfig.predictor``; calling it again changes nothing."""
    register_predictor("autobots", shipped_predictor)
