"""One frozen config dataclass per command, with units in field names and named presets.

The CLI builds these from flags; library steps take them; outputs store ``to_dict()``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path


def _to_jsonable(d: dict) -> dict:
    return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}


@dataclass(frozen=True)
class SynthConfig:
    """`p2data synth`: a synthetic scene in 7-Scenes layout.

    Attributes:
        out_dir: dataset root; the scene goes to ``out_dir/scene``.
        scene: scene name.
        sequences: number of sequences (the last ``test_sequences`` form the test split).
        frames: frames per sequence.
        seed: seeds everything.
        test_sequences: how many of the sequences go to TestSplit.txt (default: 1 if
            there are several, else 0).
        depth_noise_sigma_m: depth noise at 1 m (grows with z^2); 0 = noiseless.
        n_objects: central objects in the room.
        step_m: camera travel per frame.
        overwrite: replace an existing scene.
    """

    out_dir: Path
    scene: str = "synth"
    sequences: int = 2
    frames: int = 60
    seed: int = 0
    test_sequences: int | None = None
    depth_noise_sigma_m: float = 0.0
    n_objects: int = 10
    step_m: float = 0.015
    overwrite: bool = False

    def __post_init__(self) -> None:
        if self.sequences < 1:
            raise ValueError(f"sequences must be >= 1, got {self.sequences}")
        if self.frames < 1:
            raise ValueError(f"frames must be >= 1, got {self.frames}")
        if self.test_sequences is None:
            # One held-out sequence when there are several, as every 7-Scenes scene has.
            object.__setattr__(self, "test_sequences", min(1, self.sequences - 1))
        if not 0 <= self.test_sequences < self.sequences:
            raise ValueError(
                f"test_sequences must be in [0, {self.sequences - 1}], got {self.test_sequences}"
            )
        if self.depth_noise_sigma_m < 0:
            raise ValueError(f"depth_noise_sigma_m must be >= 0, got {self.depth_noise_sigma_m}")
        if not self.scene or "/" in self.scene or self.scene.startswith("."):
            raise ValueError(f"scene must be a plain folder name, got {self.scene!r}")

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))


@dataclass(frozen=True)
class CheckDatasetConfig:
    """`p2data check-dataset`.

    Attributes:
        root: dataset root holding ``<scene>/`` folders or ``<scene>.zip`` files.
        scenes: scenes to check; empty = every scene found under root.
        calibration: calibration name (only affects what is read, not what is checked).
    """

    root: Path
    scenes: tuple[str, ...] = ()
    calibration: str = "registered"

    def to_dict(self) -> dict:
        return _to_jsonable(asdict(self))
