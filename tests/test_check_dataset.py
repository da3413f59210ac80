"""`p2data check-dataset` on the real sample, a synthetic scene, zips and broken files."""

from __future__ import annotations

import json
import shutil
import zipfile

from click.testing import CliRunner

from p2data.config import CheckDatasetConfig
from p2data.stages.check_dataset import check_dataset, format_report
from p2data_cli.main import main
from tests.conftest import make_7scenes_zip


def run_cli(*args):
    return CliRunner().invoke(main, ["-q", *args], catch_exceptions=False)


def test_real_sample_report(real_root):
    report = check_dataset(CheckDatasetConfig(root=real_root))
    assert [s.scene for s in report.scenes] == ["stairs"]
    s = report.scenes[0]
    assert s.known_scene and not s.ok
    assert s.splits == {"train": ["seq-02", "seq-03"], "test": ["seq-01"]}
    # The sample is a shortened scene: the report must say so, sequence by sequence.
    kinds = [p.problem for p in s.problems]
    assert kinds == ["split_mismatch", "split_mismatch"]
    assert "missing seq-05, seq-06" in s.problems[0].reason
    for q in s.sequences:
        assert (q.frames_found, q.frames_expected, q.frames_ok) == (3, 500, 3)
        assert q.missing_frames == list(range(3, 500))
        assert not q.problems
        assert 0.05 < q.invalid_depth_fraction < 0.3
    text = format_report(report)
    assert "seq-01: 497 frames missing (3..499)" in text
    assert "result: PROBLEMS FOUND" in text


def test_synth_scene_is_clean_and_cli_exits_0(synth_root):
    r = run_cli("check-dataset", "--root", str(synth_root))
    assert r.exit_code == 0, r.output
    assert "scene synth" in r.output and "result: OK" in r.output
    r = run_cli("check-dataset", "--root", str(synth_root), "--json")
    d = json.loads(r.output)
    assert d["ok"] is True
    seqs = d["scenes"][0]["sequences"]
    assert [(q["sequence"], q["split"], q["frames_found"], q["frames_expected"]) for q in seqs] == [
        ("seq-01", "train", 8, 8), ("seq-02", "test", 8, 8)]


def test_broken_files_are_listed_and_exit_1(tmp_path, synth_root):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    seq = root / "synth/seq-01"
    (seq / "frame-000002.pose.txt").unlink()
    (seq / "frame-000003.depth.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    (seq / "frame-000007.color.png").unlink()
    (seq / "frame-000007.depth.png").unlink()
    (seq / "frame-000007.pose.txt").unlink()
    r = run_cli("check-dataset", "--root", str(root), "--json")
    assert r.exit_code == 1
    q = json.loads(r.output)["scenes"][0]["sequences"][0]
    assert q["frames_found"] == 7 and q["frames_ok"] == 5
    assert q["missing_frames"] == [7]
    assert q["problem_counts"] == {"missing_file": 1, "corrupt_png": 1}
    paths = sorted(p["path"] for p in q["problems"])
    assert paths[0].endswith("frame-000002.pose.txt") and paths[1].endswith(
        "frame-000003.depth.png")
    # The printed report names the file of every problem line.
    text = run_cli("check-dataset", "--root", str(root)).output
    bad = [line for line in text.splitlines() if line.strip().startswith("! ")
           and "frames missing" not in line]
    assert len(bad) == 2 and all("frame-00000" in line for line in bad), bad
    assert any(line.endswith("frame-000002.pose.txt: file is missing") for line in bad)


def test_zip_download_checks_the_same(tmp_path, real_root):
    make_7scenes_zip(real_root / "stairs", tmp_path / "stairs.zip", zipfile.ZIP_STORED)
    a = check_dataset(CheckDatasetConfig(root=tmp_path)).scenes[0]
    b = check_dataset(CheckDatasetConfig(root=real_root)).scenes[0]
    assert a.source.endswith("stairs.zip")
    assert [(q.sequence, q.frames_ok, q.invalid_depth_fraction) for q in a.sequences] == [
        (q.sequence, q.frames_ok, q.invalid_depth_fraction) for q in b.sequences]


def test_bad_root_and_scene_give_clean_errors(tmp_path):
    r = run_cli("check-dataset", "--root", str(tmp_path / "nope"))
    assert r.exit_code == 2 and "dataset root does not exist" in r.output
    (tmp_path / "x.zip").write_bytes(b"not a zip")
    r = run_cli("check-dataset", "--root", str(tmp_path), "--json")
    assert r.exit_code == 1
    problem = json.loads(r.output)["scenes"][0]["problems"][0]
    assert problem["problem"] == "bad_zip" and problem["path"].endswith("x.zip")
