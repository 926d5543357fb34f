"""Training HyPlan, NavPPO and NavA2C (paper Alg. 3, Sect. III-B), laid out as a recipe.

* :mod:`~hyplan.learning.config`: :class:`TrainConfig`, the one config (and the CLI);
* :mod:`~hyplan.learning.factories`: env, collector policy, loss and collector;
* :mod:`~hyplan.learning.batches`: the learners' ``[B, T]`` batches (episode bookkeeping,
  slot minibatches, :func:`update_batch`);
* :mod:`~hyplan.learning.loop`: :func:`train`, resume, checkpoints, the per-episode log;
* :mod:`~hyplan.learning.recording`: training episodes to MCAP;
* :mod:`~hyplan.learning.plots`: :func:`read_log`, :func:`plot_curves`;
* :mod:`~hyplan.bench.learning`: ``hyplan bench nn`` / ``train``;
* :mod:`~hyplan.learning.cli`: ``hyplan train`` (``add_train_arguments``, ``cmd_train``).
"""

from hyplan.learning.batches import EpisodeTracker, update_batch
from hyplan.learning.config import BACKENDS, METHODS, TrainConfig
from hyplan.learning.factories import (
    make_collector,
    make_env,
    make_loss,
    make_policy,
    scene_order,
    torch_threads,
)
from hyplan.learning.loop import (
    CHECKPOINT_NAME,
    LOG_NAME,
    PLOT_NAME,
    EpisodeLog,
    RunExistsError,
    TrainResult,
    checkpoint_kind,
    export_checkpoint,
    train,
)
from hyplan.learning.plots import plot_curves, read_log

__all__ = [
    "BACKENDS",
    "CHECKPOINT_NAME",
    "LOG_NAME",
    "METHODS",
    "PLOT_NAME",
    "EpisodeLog",
    "EpisodeTracker",
    "RunExistsError",
    "TrainConfig",
    "TrainResult",
    "checkpoint_kind",
    "export_checkpoint",
    "make_collector",
    "make_env",
    "make_loss",
    "make_policy",
    "plot_curves",
    "read_log",
    "scene_order",
    "torch_threads",
    "train",
    "update_batch",
]
