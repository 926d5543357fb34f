"""The episodes a viewer session can replay: one file or a run folder, with filters.

A run folder is scanned with :func:`hyplan.recording.iter_run`, so the viewer skips exactly
the files that the metrics skip and lists each with its reason; truncated episodes (no
summary) are still replayable and are listed both as episodes (outcome ``incomplete``) and
as problems. Only the small facts needed for the list are kept; an episode is read again
in full when it is selected, so a long run does not hold every image in memory.

The method filter lists the methods in the run's order, which its ``manifest.json`` records
(``"methods"``, as ``hyplan metrics`` orders its tables); methods the manifest does not name,
or every method of a folder without a readable manifest or of a single file, come after (or
alone) in name order.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from hyplan.recording import (
    Episode,
    ManifestError,
    Problem,
    RecordingError,
    iter_run,
    load_manifest,
    read_episode,
)

log = logging.getLogger(__name__)

ALL = "all"
OUTCOME_FILTERS: tuple[str, ...] = (
    ALL, "crash", "near miss", "goal", "timeout", "off road", "other", "incomplete")
"""Outcome filter choices; "near miss" is a flag beside the outcome (no-crash episodes)."""


@dataclass(frozen=True)
class EpisodeEntry:
    """What the episode list shows of one file."""

    path: Path
    method: str
    scenario: str
    scene_id: str
    seed: int
    outcome: str  # crash | goal | timeout | off_road | other | incomplete
    near_miss: bool
    n_steps: int

    @property
    def label(self) -> str:
        """Unique, human-readable name (the file name breaks ties between equal labels)."""
        flag = " + near miss" if self.near_miss else ""
        return (f"{self.method} | {self.scene_id} | seed {self.seed} | "
                f"{self.outcome}{flag} | {self.path.name}")

    def matches(self, method: str, scenario: str, outcome: str) -> bool:
        """Whether the entry passes the three filters (``ALL`` passes everything)."""
        if method != ALL and self.method != method:
            return False
        if scenario != ALL and self.scenario != scenario:
            return False
        if outcome == ALL:
            return True
        if outcome == "near miss":
            return self.near_miss
        return self.outcome == outcome.replace(" ", "_")


def entry_of(ep: Episode) -> EpisodeEntry:
    """The list entry of a read episode."""
    summary = ep.summary
    if summary is None:
        outcome, near_miss = "incomplete", bool(ep.steps.events["near_miss"].any())
    else:
        outcome, near_miss = str(summary.get("outcome", "other")), bool(summary.get("near_miss"))
    return EpisodeEntry(path=ep.path, method=ep.method, scenario=ep.scenario,
                        scene_id=ep.scene_id, seed=ep.seed, outcome=outcome,
                        near_miss=near_miss, n_steps=len(ep.steps))


@dataclass
class Catalog:
    """Episodes and problem files found under ``source`` (a ``.mcap`` file or a folder).

    ``method_order``: the methods of the folder's manifest, in run order (empty without one).
    """

    source: Path
    entries: list[EpisodeEntry] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    method_order: list[str] = field(default_factory=list)

    @classmethod
    def scan(cls, source: str | Path) -> Catalog:
        """Read every episode of ``source``; never raises for a bad file, lists it instead."""
        src = Path(source)
        cat = cls(src)
        if src.is_dir():
            cat._scan_dir(src)
        elif src.exists():
            cat._scan_file(src)
        else:
            cat.problems.append(Problem(src.name, "unreadable", f"{src} does not exist"))
        log.info("%s: %d episodes, %d problems", src, len(cat.entries), len(cat.problems))
        return cat

    def _scan_dir(self, src: Path) -> None:
        try:
            manifest = load_manifest(src) or {}
        except (ManifestError, OSError) as err:  # the episodes still replay, by name
            log.warning("%s; methods listed by name", err)
            manifest = {}
        methods = manifest.get("methods")
        if isinstance(methods, list):
            self.method_order = [str(m) for m in methods]
        episodes = iter_run(src, self.problems, include_incomplete=True)
        while True:
            try:
                ep = next(episodes)
            except StopIteration:
                break
            except Exception as err:  # a reader bug on odd bytes must not kill the viewer
                # The generator is finished after raising; the file it was on is unknown,
                # so name the folder and keep what was listed so far.
                log.warning("scanning %s failed: %s", src, err)
                log.debug("scanning %s failed", src, exc_info=True)
                self.problems.append(Problem(src.name, "error", f"{type(err).__name__}: {err}"))
                break
            self.entries.append(entry_of(ep))

    def _scan_file(self, src: Path) -> None:
        try:
            ep = read_episode(src)
        except RecordingError as err:
            self.problems.append(Problem(src.name, err.kind, err.reason))
            return
        except Exception as err:  # same reason as in _scan_dir
            log.warning("reading %s failed: %s", src, err)
            log.debug("reading %s failed", src, exc_info=True)
            self.problems.append(Problem(src.name, "error", f"{type(err).__name__}: {err}"))
            return
        if not ep.complete:
            self.problems.append(Problem(src.name, "incomplete", ep.recovery.reason))
        self.entries.append(entry_of(ep))

    # --- filters ---

    @property
    def methods(self) -> list[str]:
        """The recorded methods in the manifest's (run) order, the others after by name."""
        order = {name: i for i, name in enumerate(dict.fromkeys(self.method_order))}
        return sorted({e.method for e in self.entries}, key=lambda m: (order.get(m, len(order)), m))

    @property
    def scenarios(self) -> list[str]:
        return sorted({e.scenario for e in self.entries})

    def filter(self, method: str = ALL, scenario: str = ALL,
               outcome: str = ALL) -> list[EpisodeEntry]:
        """Entries passing all three filters, in file-name order."""
        return [e for e in self.entries if e.matches(method, scenario, outcome)]

    def by_label(self, label: str) -> EpisodeEntry | None:
        return next((e for e in self.entries if e.label == label), None)

    def nothing_to_show(self) -> str | None:
        """One line saying why there is no episode to replay, or None when there is one."""
        if self.entries:
            return None
        src = self.source
        if self.problems and not src.is_dir():
            p = self.problems[0]
            return f"{src} is not a readable HyPlan episode ({p.kind}: {p.reason})"
        if self.problems:
            shown = "; ".join(f"{p.file}: {p.kind}: {p.reason}" for p in self.problems[:3])
            more = f"; {len(self.problems) - 3} more" if len(self.problems) > 3 else ""
            return (f"no readable episode in {src}: {len(self.problems)} .mcap file(s) "
                    f"skipped ({shown}{more})")  # fmt: skip
        runs = sorted(d for d in src.iterdir() if d.is_dir() and any(d.glob("*.mcap")))
        if runs:
            names = ", ".join(str(d) for d in runs[:3]) + (", ..." if len(runs) > 3 else "")
            return f"no episode files (.mcap) in {src} itself; its run folders: {names}"
        return (f"no episode files (.mcap) in {src}; give a run folder of `hyplan evaluate` "
                "or `hyplan demo`, or one .mcap file")
