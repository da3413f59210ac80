"""Every field of every command's config says what it is (p2data.fields.ROLES): what the
outputs are made from, what is only recorded, how the command runs. What a re-run compares
follows from it."""

from __future__ import annotations

import ast
import dataclasses
import importlib
from pathlib import Path

import pytest

from p2data.config import BuildPairsConfig
from p2data.errors import InputError
from p2data.fields import ROLES, names_with
from p2data.stages.pairs import build_pairs

ROOT = Path(__file__).parents[1]


def _config_classes() -> list[type]:
    """Every dataclass named *Config (and Thresholds) under p2data/ and p2net/."""
    out = []
    for pkg in ("p2data", "p2net"):
        for path in (ROOT / pkg).rglob("*.py"):
            tree = ast.parse(path.read_text())
            names = [n.name for n in tree.body if isinstance(n, ast.ClassDef)
                     and (n.name.endswith("Config") or n.name == "Thresholds")]
            if not names:
                continue
            mod = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(
                ".__init__")
            m = importlib.import_module(mod)
            out += [getattr(m, n) for n in names if dataclasses.is_dataclass(getattr(m, n))]
    return out


def test_every_config_field_declares_its_role():
    classes = _config_classes()
    assert len(classes) >= 12, [c.__name__ for c in classes]
    missing = [f"{c.__name__}.{f.name}" for c in classes for f in dataclasses.fields(c)
               if f.metadata.get("role") not in ROLES]
    assert not missing, missing


def test_the_shards_store_content_and_record_fields_and_a_rerun_compares_content(
        synth_root, tmp_path):
    assert set(names_with(BuildPairsConfig, "record")) == {"preset"}
    assert {"root", "out_dir", "workers", "overwrite", "sequences", "executor",
            "ray_address"} == set(names_with(BuildPairsConfig, "run"))
    c = BuildPairsConfig.from_preset("p2net", root=synth_root, scene="synth",
                                     out_dir=tmp_path, split="all")
    assert set(c.data_dict()) == set(c.content_dict()) | {"preset"}
    first = build_pairs(c)[:-1]
    t = [p.stat().st_mtime_ns for p in first]
    # Another preset name with the same values keeps every shard.
    again = build_pairs(dataclasses.replace(c, preset="cpu"))[:-1]
    assert [p.stat().st_mtime_ns for p in again] == t
    # Another voxel size is another build: refused without overwrite, then rebuilt.
    with pytest.raises(InputError, match="another build"):
        build_pairs(dataclasses.replace(c, voxel_size_m=0.02))
    build_pairs(dataclasses.replace(c, voxel_size_m=0.02, overwrite=True))
    assert [p.stat().st_mtime_ns for p in first] != t
