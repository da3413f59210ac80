"""Our errors, under one root, and the record of an item skipped instead of raising.

Every error we raise for something a user can act on is a :class:`P2DataError`: the
commands show it (and file-system errors on the user's own paths) as one line with exit
status 2. Any other exception is a bug of ours and keeps its traceback (cli/common.py).
Each also derives from the builtin type a caller would catch (``ValueError``,
``FileNotFoundError``, ...), so library code that caught those keeps working.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path


class P2DataError(Exception):
    """The root of our errors: what a user can fix or must know, said in one line that
    names the file and what to do."""


class InputError(P2DataError, ValueError):
    """Input a user can fix: a flag or config value, a file given to a command, data that
    contradicts what a command needs. The message says what is wrong and what to do."""


class MissingInput(P2DataError, FileNotFoundError):
    """A file or folder a command needs is not there (a shard, a checkpoint, a features
    file); the message names it and says how to make it."""


class OutputExists(P2DataError, FileExistsError):
    """An output folder holds something the command would replace; the message names the
    flag that replaces it (or continues it)."""


class WriteError(P2DataError, OSError):
    """An output could not be written (disk full, quota, a read-only folder). The message
    names the output file and says what is kept."""


class WorkerLost(P2DataError, RuntimeError):
    """A worker process of a build died (killed, out of memory); the message names the
    output and says that a re-run resumes."""


class OutputLocked(P2DataError, RuntimeError):
    """Another build holds the output folder (p2data.stages.locks); the message names the
    holder."""


class DatasetError(P2DataError, ValueError):
    """A problem with an input file or folder.

    The message always names the file and says what to do about it.

    Attributes:
        path: the offending file or folder (for members of a zip: ``archive.zip!member``).
        problem: short machine-readable kind, e.g. ``"missing_file"``, ``"corrupt_png"``.
    """

    def __init__(self, path: str | Path, problem: str, message: str, hint: str = "") -> None:
        self.path = str(path)
        self.problem = problem
        self.message = message
        self.hint = hint
        text = f"{self.path}: {message}"
        if hint:
            text += f" ({hint})"
        super().__init__(text)


class UnusableFrame(DatasetError):
    """A frame the source itself marks as having no usable data (a pose of inf/NaN in
    12-Scenes or ScanNet, a TUM frame outside the ground truth or without a depth frame
    within 0.02 s). Not a broken file: always a recorded skip, also with
    ``on_error="fail"``."""


@dataclass(frozen=True)
class SkippedItem:
    """One input left out, with why; later stages count and report these.

    Attributes:
        scene: scene name.
        sequence: sequence name (``seq-XX``) or ``""`` when the problem is scene-wide.
        frame_index: frame number, or -1 when not a single frame.
        path: file that caused the skip.
        problem: kind of problem (see :class:`DatasetError`).
        reason: the full, human-readable message.
    """

    scene: str
    sequence: str
    frame_index: int
    path: str
    problem: str
    reason: str

    @classmethod
    def from_error(
        cls, err: DatasetError, scene: str, sequence: str = "", frame_index: int = -1
    ) -> SkippedItem:
        return cls(scene, sequence, frame_index, err.path, err.problem, str(err))

    def to_dict(self) -> dict:
        return asdict(self)


class DownloadError(P2DataError):
    """A download that failed (the network, the server, a size or digest that does not
    match, a full disk): the message names the URL or file and says what to do."""
