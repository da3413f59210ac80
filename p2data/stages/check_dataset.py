"""`p2data check-dataset`: what is present, what is missing, what is broken, per sequence."""

from __future__ import annotations

import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from p2data.config import CheckDatasetConfig
from p2data.datasets.sevenscenes import FRAME_KINDS, SevenScenesScene, open_scene
from p2data.errors import DatasetError

log = logging.getLogger(__name__)


@dataclass
class Problem:
    """One thing wrong, with the file it concerns."""

    path: str
    problem: str
    reason: str


@dataclass
class SequenceReport:
    """Findings for one sequence.

    Attributes:
        invalid_depth_fraction: mean over readable frames of the fraction of depth pixels
            that are 0 or 65535; None when no frame could be read.
    """

    sequence: str
    split: str
    frames_expected: int | None
    frames_found: int
    frames_ok: int
    missing_frames: list[int] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    problem_counts: dict[str, int] = field(default_factory=dict)
    invalid_depth_fraction: float | None = None


@dataclass
class SceneReport:
    """Findings for one scene."""

    scene: str
    source: str
    known_scene: bool
    splits: dict[str, list[str]] = field(default_factory=dict)
    problems: list[Problem] = field(default_factory=list)
    sequences: list[SequenceReport] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems and all(
            not s.problems and not s.missing_frames for s in self.sequences
        )


@dataclass
class DatasetReport:
    """Findings for every scene checked."""

    root: str
    scenes: list[SceneReport]

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.scenes)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["ok"] = self.ok
        for sd, s in zip(d["scenes"], self.scenes, strict=True):
            sd["ok"] = s.ok
        return d


def find_scenes(root: Path) -> list[str]:
    """Scene names under ``root``: folders holding a split file, and ``*.zip`` archives."""
    if not root.is_dir():
        raise DatasetError(
            root, "missing_root", "dataset root does not exist",
            "pass --root, set P2DATA_7SCENES_ROOT, or make one with `p2data synth`",
        )
    names = set()
    for p in root.iterdir():
        if p.is_dir() and any((p / n).exists() for n in ("TrainSplit.txt", "TestSplit.txt")):
            names.add(p.name)
        elif p.is_file() and p.suffix == ".zip":
            names.add(p.stem)
    return sorted(names)


def _ranges(indices: list[int]) -> str:
    """Compact text for a list of frame indices: 3..499, 501."""
    if not indices:
        return ""
    parts, start, prev = [], indices[0], indices[0]
    for i in indices[1:] + [None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        parts.append(f"{start}" if start == prev else f"{start}..{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(parts)


def check_sequence(scene: SevenScenesScene, sequence: str, split: str) -> SequenceReport:
    """Read every frame of a sequence and record what is wrong."""
    expected = scene.expected_frames(sequence)
    files = scene.frame_files(sequence)
    rep = SequenceReport(sequence, split, expected, len(files), 0)
    if not scene.source.has_sequence(sequence):
        rep.problems.append(Problem(
            scene.source.path_of(sequence, ""), "missing_sequence",
            f"{sequence} is listed in the {split} split but is not present",
        ))
    if expected is not None:
        rep.missing_frames = sorted(set(range(expected)) - set(files))
        extra = sorted(set(files) - set(range(expected)))
        if extra:
            rep.problems.append(Problem(
                scene.source.path_of(sequence, ""), "unexpected_frames",
                f"frames beyond the expected {expected}: {_ranges(extra)}",
            ))
    invalid = []
    for index in tqdm(sorted(files), desc=f"check {scene.scene}/{sequence}", leave=False,
                      disable=None):
        missing_kinds = [k for k in FRAME_KINDS if k not in files[index]]
        if missing_kinds:
            for k in missing_kinds:
                rep.problems.append(Problem(
                    scene.frame_path(sequence, index, k), "missing_file", "file is missing"))
            continue
        try:
            frame = scene.read_frame(sequence, index)
        except DatasetError as e:
            rep.problems.append(Problem(e.path, e.problem, str(e)))
            continue
        rep.frames_ok += 1
        invalid.append(float(np.mean(frame.depth_m == 0)))
    for p in rep.problems:
        rep.problem_counts[p.problem] = rep.problem_counts.get(p.problem, 0) + 1
    if invalid:
        rep.invalid_depth_fraction = float(np.mean(invalid))
    return rep


def check_scene(root: Path, name: str, calibration: str = "registered") -> SceneReport:
    """Check one scene: split files against the manifest, then every sequence."""
    try:
        scene = open_scene(root, name, calibration)
    except DatasetError as e:
        rep = SceneReport(name, str(root), False)
        rep.problems.append(Problem(e.path, e.problem, str(e)))
        return rep
    info = scene.info
    rep = SceneReport(name, scene.source.describe(), info is not None and
                      scene.synth_info() is None)
    for which in ("train", "test"):
        try:
            rep.splits[which] = scene.split(which)
        except DatasetError as e:
            rep.problems.append(Problem(e.path, e.problem, str(e)))
            rep.splits[which] = []
        if rep.known_scene:
            want = list(getattr(info, which))
            have = rep.splits[which]
            lacking = [s for s in want if s not in have]
            extra = [s for s in have if s not in want]
            if lacking or extra:
                rep.problems.append(Problem(
                    scene.source.path_of("", f"{which.title()}Split.txt"), "split_mismatch",
                    f"{which} split lists {', '.join(have) or 'nothing'}; 7-Scenes has "
                    f"{', '.join(want)}"
                    + (f" (missing {', '.join(lacking)})" if lacking else "")
                    + (f" (not in 7-Scenes: {', '.join(extra)})" if extra else ""),
                ))
    for which in ("train", "test"):
        for seq in rep.splits[which]:
            rep.sequences.append(check_sequence(scene, seq, which))
    return rep


def check_dataset(cfg: CheckDatasetConfig) -> DatasetReport:
    """Check the scenes of ``cfg`` (all scenes found under the root when none are named)."""
    root = Path(cfg.root)
    names = list(cfg.scenes) or find_scenes(root)
    if not names:
        raise DatasetError(
            root, "missing_scene", "no scene folder or zip found here",
            "point --root at the folder that holds <scene>/ or <scene>.zip",
        )
    log.info("checking %s under %s", ", ".join(names), root)
    return DatasetReport(str(root), [check_scene(root, n, cfg.calibration) for n in names])


def format_report(report: DatasetReport) -> str:
    """Human-readable report."""
    lines = [f"dataset root: {report.root}"]
    for s in report.scenes:
        status = "OK" if s.ok else "PROBLEMS"
        kind = "7-Scenes scene" if s.known_scene else "scene"
        lines.append(f"\n{kind} {s.scene} ({s.source}): {status}")
        for which, seqs in s.splits.items():
            lines.append(f"  {which}: {', '.join(seqs) or '-'}")
        for p in s.problems:
            lines.append(f"  ! {p.reason}")
        if s.sequences:
            lines.append(f"  {'sequence':<9} {'split':<6} {'found':>6} {'expected':>9} "
                         f"{'ok':>6} {'bad':>5} {'invalid depth':>14}")
        for q in s.sequences:
            exp = "?" if q.frames_expected is None else str(q.frames_expected)
            inv = "-" if q.invalid_depth_fraction is None else f"{q.invalid_depth_fraction:.1%}"
            lines.append(f"  {q.sequence:<9} {q.split:<6} {q.frames_found:>6} {exp:>9} "
                         f"{q.frames_ok:>6} {len(q.problems):>5} {inv:>14}")
        for q in s.sequences:
            if q.missing_frames:
                lines.append(f"  ! {q.sequence}: {len(q.missing_frames)} frames missing "
                             f"({_ranges(q.missing_frames)})")
            for p in q.problems[:20]:
                lines.append(f"  ! {p.reason}")
            if len(q.problems) > 20:
                lines.append(f"  ! ... and {len(q.problems) - 20} more problems in {q.sequence}")
    lines.append("\nresult: " + ("OK" if report.ok else "PROBLEMS FOUND"))
    return "\n".join(lines)
