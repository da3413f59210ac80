"""build-pairs under faults: a second build into the same output, a full disk, progress."""

from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

from p2data import schema
from p2data.config import BuildPairsConfig
from p2data.stages import pairs as bp
from p2data.stages.locks import OutputLocked, output_lock
from p2data_cli.main import main


def _cfg(root: Path, out: Path, **kw) -> BuildPairsConfig:
    # frames_per_shard 5: the 8-frame sequences make 2 shards each
    return BuildPairsConfig.from_preset("p2net", root=root, scene="synth", out_dir=out,
                                        split="all", frames_per_shard=5, **kw)


HOLD = ("import sys, time\n"
        "from pathlib import Path\n"
        "from p2data.stages.locks import output_lock\n"
        "with output_lock(Path(sys.argv[1])):\n"
        "    print('held', flush=True)\n"
        "    time.sleep(600)\n")


def _hold(folder: Path) -> subprocess.Popen:
    """Another process holding ``folder``'s build lock until it is killed."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(folder)], stdout=subprocess.PIPE,
                            text=True, cwd=Path(__file__).parents[1])
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_build_into_the_same_scene_says_who_holds_it(synth_root, tmp_path):
    out = tmp_path / "out"
    (out / "synth").mkdir(parents=True)
    holder = _hold(out / "synth")
    try:
        with pytest.raises(OutputLocked, match=rf"pid {holder.pid} on {socket.gethostname()}"):
            bp.build_pairs(_cfg(synth_root, out))
        r = CliRunner().invoke(main, ["build-pairs", "--root", str(synth_root), "--scene",
                                      "synth", "--out", str(out), "-q"])
        assert r.exit_code == 2 and "another build is writing here" in r.output
    finally:
        holder.kill()  # SIGKILL: the kernel releases its lock, no stale file to guess about
        holder.wait()
    paths = bp.build_pairs(_cfg(synth_root, out))
    assert len(paths) == 5 and not (out / "synth/.build.lock").exists()


def test_a_lock_file_without_a_holder_is_no_lock(tmp_path):
    # What a lock file says is only who held it; the kernel's lock is what counts.
    (tmp_path / ".build.lock").write_text(json.dumps({"pid": 1, "host": "elsewhere",
                                                      "since": "x"}))
    with output_lock(tmp_path):
        holder = json.loads((tmp_path / ".build.lock").read_text())
        assert holder["pid"] == os.getpid() and holder["host"] == socket.gethostname()
        with pytest.raises(OutputLocked, match=rf"pid {os.getpid()}"):
            with output_lock(tmp_path):  # not re-entrant either: one build per folder
                pass
    assert not (tmp_path / ".build.lock").exists()
    with output_lock(tmp_path, wait_s=0.5):
        pass


def test_disk_full_mid_build_keeps_complete_shards_and_resumes(synth_root, tmp_path,
                                                               monkeypatch):
    out = tmp_path / "out"
    real = schema.ShardWriter.add_pair
    calls = {"n": 0}

    def full_disk(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 8:  # in the second shard (the first has 5 pairs)
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *a, **kw)

    monkeypatch.setattr(schema.ShardWriter, "add_pair", full_disk)
    with pytest.raises(OSError, match=r"synth/seq-01-part001.h5: the shard could not be "
                                      r"written .*No space left.*re-run resumes"):
        bp.build_pairs(_cfg(synth_root, out))
    left = sorted(p.name for p in (out / "synth").iterdir())
    assert left == ["seq-01-part000.h5"]  # no temporary file, no lock, the complete shard
    assert schema.validate(out / "synth/seq-01-part000.h5") == []
    monkeypatch.setattr(schema.ShardWriter, "add_pair", real)
    first = (out / "synth/seq-01-part000.h5").stat().st_mtime_ns
    paths = bp.build_pairs(_cfg(synth_root, out))
    assert [p.name for p in paths[:-1]] == ["seq-01-part000.h5", "seq-01-part001.h5",
                                            "seq-02-part000.h5", "seq-02-part001.h5"]
    assert (out / "synth/seq-01-part000.h5").stat().st_mtime_ns == first  # kept, not rebuilt
    m = json.loads(paths[-1].read_text())["scenes"]["synth"]["all"]["shards"]
    assert m[0]["build"] == "kept from an earlier build"
    assert m[1]["build"]["seconds"] > 0 and m[1]["build"]["cpu_seconds"] > 0
    assert m[1]["build"]["peak_rss_mb"] > 50


def test_progress_is_logged_per_shard(synth_root, tmp_path, caplog):
    caplog.set_level("INFO", logger="p2data.stages")
    bp.build_pairs(_cfg(synth_root, tmp_path / "out"))
    lines = [r.getMessage() for r in caplog.records if r.getMessage().endswith("/4)")]
    assert len(lines) == 4 and lines[-1].endswith("(4/4)")
    assert "seq-02-part001.h5: 3 pairs" in lines[-1]


@pytest.mark.slow
def test_a_real_write_failure_exits_with_the_error_not_a_crash(synth_root, tmp_path):
    # A real failing filesystem for the shard: the process may write at most 3 MB per file
    # (RLIMIT_FSIZE, as a nearly full disk), so HDF5's writes and its close fail. HDF5
    # then crashed the interpreter at exit (SIGSEGV, 139) after the right message; the CLI
    # must leave with its own error code, its temporary shard and lock gone.
    script = ("import resource, signal, sys\n"
              "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
              "resource.setrlimit(resource.RLIMIT_FSIZE, (3_000_000, 3_000_000))\n"
              "from p2data_cli.main import main\n"
              "main()\n")
    out = tmp_path / "out"
    args = ["build-pairs", "--root", str(synth_root), "--scene", "synth", "--split", "all",
            "--out", str(out), "-q"]
    r = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True,
                       timeout=600, cwd=Path(__file__).parents[1])
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "the shard could not be written" in r.stderr and "re-run resumes" in r.stderr
    assert not [p for p in (out / "synth").iterdir() if p.name.startswith(".")]
    # Without the limit the same command builds the shards.
    r = subprocess.run([sys.executable, "-m", "p2data_cli.main", *args], capture_output=True,
                       text=True, timeout=600, cwd=Path(__file__).parents[1])
    assert r.returncode == 0, r.stderr[-2000:]
    assert all(schema.validate(p) == [] for p in (out / "synth").glob("*.h5"))
