"""``docs/foxglove.md`` names every recorded topic, and each message path it gives a Plot,
State Transitions or Raw Messages panel exists in a recorded episode."""

from __future__ import annotations

import json
import re
from pathlib import Path

from mcap.reader import make_reader

from hyplan.recording import TOPIC_NAMES
from tests.viewer.conftest import _meta, write_episode

DOC = Path(__file__).resolve().parents[2] / "docs" / "foxglove.md"
_PATH = re.compile(r"`(/[a-z_/]+)((?:\.[A-Za-z_]+|\[\d+\])+)`")


def _resolve(record: object, path: str) -> object:
    for name, index in re.findall(r"\.([A-Za-z_]+)|\[(\d+)\]", path):
        record = record[name] if name else record[int(index)]  # type: ignore[index]
    return record


def test_the_foxglove_doc_names_every_topic() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert [t for t in TOPIC_NAMES if f"`{t}`" not in text and f"`{t}." not in text] == []


def test_the_foxglove_doc_message_paths_exist(tmp_path: Path) -> None:
    path = write_episode(tmp_path / "ep.mcap", _meta("hyplan", "S1/test/0000", 0), 5, "goal",
                         confidence=True)
    first: dict[str, dict] = {}
    with path.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            first.setdefault(channel.topic, json.loads(message.data))
    paths = _PATH.findall(DOC.read_text(encoding="utf-8"))
    assert len(paths) >= 10
    for topic, field in paths:
        assert topic in first, topic
        _resolve(first[topic], field)  # raises KeyError / IndexError if the doc is wrong
