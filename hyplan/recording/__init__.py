"""Per-episode MCAP recording and reading (DESIGN.md, "Recording").

Topics and schemas: :mod:`hyplan.recording.schemas` (every topic name is defined there
once; import ``schemas.TOPIC_*``). Writing: :class:`EpisodeWriter` (one file per episode,
``writer.py``; its Foxglove views: ``foxglove.py``) and :class:`RunWriter` (a run folder with
``manifest.json``, ``run.py``; file names: ``names.py``); :func:`scene_parameters` gives the
layout's ``scene`` record. Reading: :func:`read_episode` and :func:`iter_run`,
robust to truncated, corrupt and foreign files. Episode outcomes: :mod:`.outcome`. Depends
on numpy, cv2 and mcap only (envs only inside ``scene_parameters``, which the viewer never
calls), so the viewer needs no torch.
"""

from hyplan.recording.names import episode_filename, parse_episode_filename, split_scene_id
from hyplan.recording.reader import (
    CorruptEpisodeError,
    Episode,
    ForeignFileError,
    IncompatibleVersionError,
    Problem,
    RecordingError,
    Recovery,
    RunContents,
    Steps,
    iter_run,
    load_manifest,
    read_episode,
    read_run,
)
from hyplan.recording.run import ManifestError, RunLockedError, RunWriter, run_lock
from hyplan.recording.scene_params import scene_parameters
from hyplan.recording.schemas import DEFAULT_EGO_SIZE_M, SCHEMA_VERSION, TOPIC_NAMES, TOPICS
from hyplan.recording.writer import EpisodeWriter

__all__ = [
    "DEFAULT_EGO_SIZE_M",
    "SCHEMA_VERSION",
    "TOPICS",
    "TOPIC_NAMES",
    "CorruptEpisodeError",
    "Episode",
    "EpisodeWriter",
    "ForeignFileError",
    "IncompatibleVersionError",
    "Problem",
    "RecordingError",
    "Recovery",
    "RunContents",
    "ManifestError",
    "RunLockedError",
    "RunWriter",
    "run_lock",
    "Steps",
    "episode_filename",
    "iter_run",
    "load_manifest",
    "parse_episode_filename",
    "read_episode",
    "read_run",
    "scene_parameters",
    "split_scene_id",
]
