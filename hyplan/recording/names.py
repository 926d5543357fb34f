"""Scene ids and episode file names: ``"S3/test/0412"`` and ``{method}__S3-test-0412__seed7.mcap``.

One place for both shapes: the writer checks an episode's ``scene_id`` with
:func:`split_scene_id`, a run folder names its files with :func:`episode_filename`, and
``hyplan metrics --same-scenes`` reads them back with :func:`parse_episode_filename`.
"""

from __future__ import annotations

import os
import urllib.parse

_SAFE = "-.+_"  # characters besides alphanumerics that stay as they are in file names


def split_scene_id(scene_id: str) -> tuple[str, str, int]:
    """``"S3/test/0412"`` -> ``("S3", "test", 412)``; ValueError for another shape."""
    parts = scene_id.split("/")
    if len(parts) != 3 or not parts[2].isdigit() or not parts[0] or not parts[1]:
        raise ValueError(f"scene_id must be 'scenario/split/index', got {scene_id!r}")
    return parts[0], parts[1], int(parts[2])


def episode_filename(method: str, scene_id: str, seed: int) -> str:
    """``{method}__{scenario}-{split}-{index:04d}__seed{seed}.mcap``, reversible.

    Characters outside ``[A-Za-z0-9-.+_]`` are percent-encoded (and ``_`` outside the
    method, ``-`` inside the split), so :func:`parse_episode_filename` can always split the
    name back.
    """
    scenario, split, index = split_scene_id(scene_id)
    for field_name, text in (("method", method), ("scene id", scene_id)):
        try:
            text.encode("utf-8")
        except UnicodeEncodeError:  # a lone surrogate: no file name can hold it
            raise ValueError(f"episode file name: the {field_name} {text!r} is not valid "
                             "UTF-8 text") from None  # fmt: skip
    q = urllib.parse.quote
    # "_" is escaped right of the method so that the last two "__" always separate fields,
    # and "-" inside the split so that the last two "-" of the scene part do.
    # (quote never escapes "_" itself, hence the replace.)
    scen = q(scenario, safe="-.+").replace("_", "%5F")
    spl = q(split, safe=".+").replace("_", "%5F").replace("-", "%2D")
    return f"{q(method, safe=_SAFE)}__{scen}-{spl}-{index:04d}__seed{int(seed)}.mcap"


def parse_episode_filename(name: str) -> tuple[str, str, int]:
    """Inverse of :func:`episode_filename`: ``(method, scene_id, seed)``; ValueError if foreign."""
    base = os.path.basename(name)
    if not base.endswith(".mcap"):
        raise ValueError(f"not an episode file name: {name!r}")
    try:
        method_q, scene_q, seed_q = base[: -len(".mcap")].rsplit("__", 2)
        scenario_q, split_q, index_q = scene_q.rsplit("-", 2)
        if not seed_q.startswith("seed") or not index_q.isdigit():
            raise ValueError
        seed = int(seed_q[len("seed"):])
    except ValueError:
        raise ValueError(f"not an episode file name: {name!r}") from None
    uq = urllib.parse.unquote
    return uq(method_q), f"{uq(scenario_q)}/{uq(split_q)}/{index_q}", seed



__all__ = ["episode_filename", "parse_episode_filename", "split_scene_id"]
