"""Per-episode MCAP recording and reading (DESIGN.md, "Recording").

Topics and schemas: :mod:`hyplan.recording.schemas`. Writing: :class:`EpisodeWriter` (one
file per episode) and :class:`RunWriter` (a run folder with ``manifest.json``). Reading:
:func:`read_episode` and :func:`iter_run`, robust to truncated, corrupt and foreign files.
Depends on numpy, cv2 and mcap only, so metrics and the viewer need no torch.
"""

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
from hyplan.recording.schemas import SCHEMA_VERSION, TOPICS
from hyplan.recording.writer import (
    EpisodeWriter,
    RunWriter,
    bench_recording,
    episode_filename,
    parse_episode_filename,
    split_scene_id,
)

__all__ = [
    "SCHEMA_VERSION",
    "TOPICS",
    "CorruptEpisodeError",
    "Episode",
    "EpisodeWriter",
    "ForeignFileError",
    "IncompatibleVersionError",
    "Problem",
    "RecordingError",
    "Recovery",
    "RunContents",
    "RunWriter",
    "Steps",
    "bench_recording",
    "episode_filename",
    "iter_run",
    "load_manifest",
    "parse_episode_filename",
    "read_episode",
    "read_run",
    "split_scene_id",
]
