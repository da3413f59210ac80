"""The judging helpers of bench/faults.py and its classes that run commands rather than
damage inputs: kills at seeded random times, two commands at once, resources (peak memory, a
disk that fills), the same bytes under other BLAS kernels, and the soak (issue 53)."""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: One thread per process: the bench's timings and kill points do not depend on the cores.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
       "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


@dataclass
class Ran:
    rc: int
    out: str
    err: str
    seconds: float


def bin_of(name: str) -> str:
    """The console script ``name`` of the running interpreter's environment."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else (shutil.which(name) or name)


def run(cmd: list[str], env: dict | None = None, timeout: float = 900,
        preexec=None) -> Ran:
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                           env={**ENV, **(env or {})}, preexec_fn=preexec, cwd=REPO)
        return Ran(p.returncode, p.stdout, p.stderr, time.monotonic() - t0)
    except subprocess.TimeoutExpired as e:
        return Ran(-9, str(e.stdout or ""), f"TIMEOUT after {timeout} s\n{e.stderr or ''}",
                   time.monotonic() - t0)


def ERROR(err: str) -> str:  # noqa: N802 - reads as the record's field
    """The command's ``error:`` line(s), for the record."""
    return " | ".join(line for line in err.splitlines() if line.startswith("error:"))[:400]


def judge_exit(r: Ran, names: tuple[str, ...]) -> list[str]:
    """Violations of the exit rule: 0, or 2 with one ``error:`` line naming one of
    ``names``; never a traceback."""
    v = []
    if "Traceback (most recent call last)" in r.err:
        tail = [line for line in r.err.splitlines() if line.strip()][-1:]
        v.append(f"traceback: {tail[0][:200] if tail else ''}")
    if r.rc not in (0, 2):
        v.append(f"exit status {r.rc}")
    if r.rc == 2:
        lines = [line for line in r.err.splitlines() if line.strip()]
        errors = [line for line in lines if line.startswith("error:")]
        # our own log lines may come before it (-q keeps warnings); anything else is not
        # the one line (a library's print, a continuation of a broken line)
        foreign = [line for line in lines if not line.startswith("error:") and
                   not LOG_LINE.match(line)]
        if len(errors) != 1:
            v.append(f"{len(errors)} error lines")
        elif foreign:
            v.append(f"stderr holds {len(foreign)} other line(s): {foreign[0][:120]}")
        elif names and not any(n in errors[0] for n in names):
            v.append(f"the error names none of {list(names)}: {errors[0][:200]}")
    return v


#: A line of our own logging (p2data's CLI: "HH:MM:SS LEVEL logger: message").
LOG_LINE = re.compile(r"^\d\d:\d\d:\d\d (DEBUG|INFO|WARNING|ERROR) (p2data|p2net)[\w.]*: ")


def stale_files(folder: Path) -> list[str]:
    """Temporary files, locks and hidden leftovers under ``folder``."""
    if not folder.exists():
        return []
    return [f"left behind: {p.relative_to(folder)}" for p in sorted(folder.rglob("*"))
            if p.name.startswith(".") or p.name.endswith((".tmp", ".part", ".partial"))]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(folder: Path, pattern: str = "*.h5") -> dict[str, str]:
    """Relative path -> sha256 of the files matching ``pattern`` under ``folder``."""
    if not folder.exists():
        return {}
    return {p.relative_to(folder).as_posix(): sha256(p) for p in sorted(folder.rglob(pattern))
            if p.is_file()}


def manifest_vs_disk(out: Path) -> list[str]:
    """The build manifest lists exactly the shards on disk, each with its bytes' sha256."""
    m = out / "manifest.json"
    on_disk = snapshot(out)
    if not m.exists():
        return [f"shards without a manifest: {sorted(on_disk)}"] if on_disk else []
    try:
        doc = json.loads(m.read_text())
    except ValueError as e:
        return [f"manifest.json unreadable: {e}"]
    listed = {}
    for scene in doc.get("scenes", {}).values():
        for entry in scene.values():
            for s in entry.get("shards", []):
                if s["path"] in listed and listed[s["path"]] != s["sha256"]:
                    return [f"manifest lists {s['path']} twice with different sha256"]
                listed[s["path"]] = s["sha256"]
    v = [f"manifest lists a missing shard {k}" for k in listed if k not in on_disk]
    v += [f"manifest's sha256 of {k} is stale" for k in listed
          if k in on_disk and on_disk[k] != listed[k]]
    v += [f"shard not in the manifest: {k}" for k in on_disk if k not in listed]
    return v


def shards_valid(out: Path) -> list[str]:
    from p2data import schema

    v = []
    for p in sorted(out.rglob("*.h5")):
        try:
            problems = schema.validate(p, full=True)
        except Exception as e:  # noqa: BLE001 - a validator that raises is a finding
            problems = [f"the validator raised {type(e).__name__}: {e}"]
        if problems:
            v.append(f"invalid shard {p.relative_to(out)}: {problems[0][:160]}")
    return v


def copy_tree(src: Path, dst: Path) -> None:
    shutil.copytree(src, dst, symlinks=True)


def normalised_manifest(out: Path) -> dict:
    """The manifest less what differs between equal builds (times, memory, the run's
    folders, whether a shard was kept)."""
    doc = json.loads((out / "manifest.json").read_text())
    doc.pop("created_at", None)
    for scene in doc.get("scenes", {}).values():
        for entry in scene.values():
            entry.pop("seconds", None)
            entry.pop("run", None)
            for s in entry.get("shards", []):
                s.pop("build", None)
    return doc


def same_build(out: Path, clean: Path) -> list[str]:
    """Violations of 'equals a clean run': shard bytes and the manifest less timings."""
    a, b = snapshot(out), snapshot(clean)
    v = [f"shard {k} differs from the clean run's" for k in sorted(set(a) | set(b))
         if a.get(k) != b.get(k)]
    if (clean / "manifest.json").exists():
        if not (out / "manifest.json").exists():
            v.append("no manifest after the re-run")
        elif normalised_manifest(out) != normalised_manifest(clean):
            v.append("manifest differs from the clean run's (beyond timings)")
    return v


#: Keys of an output's JSON record that differ between equal runs: times, the output
#: folder, and how an export got there (new or resumed, files written or kept).
VOLATILE = ("created_at", "seconds", "out_dir", "cpu_seconds", "peak_rss_mb", "mode", "files")


def _drop_volatile(doc):
    if isinstance(doc, dict):
        return {k: _drop_volatile(v) for k, v in doc.items() if k not in VOLATILE}
    if isinstance(doc, list):
        return [_drop_volatile(v) for v in doc]
    return doc


def same_files(out: Path, clean: Path) -> list[str]:
    """Every file's bytes equal the clean run's; the JSON records less their times and
    output folder."""
    a, b = snapshot(out, "*"), snapshot(clean, "*")
    v = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) == b.get(k):
            continue
        if k.endswith(".json") and k in a and k in b:
            ja, jb = (json.loads((d / k).read_text()) for d in (out, clean))
            if _drop_volatile(ja) == _drop_volatile(jb):
                continue
        v.append(f"{k} differs from the clean run's")
    return v


def clean_run(cmd: list[str], out: Path, env: dict | None = None) -> Ran:
    shutil.rmtree(out, ignore_errors=True)
    r = run(cmd, env=env)
    assert r.rc == 0, (cmd, r.err[-3000:])
    return r


def killed(cmd: list[str], after_s: float, env: dict | None = None) -> tuple[bool, str]:
    """Start ``cmd`` in its own session and SIGKILL the whole group after ``after_s``;
    returns (whether it was still running, its stderr)."""
    with tempfile.TemporaryFile("w+") as err:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=REPO,
                             env={**ENV, **(env or {})}, start_new_session=True)
        try:
            p.wait(timeout=after_s)
            alive = False
        except subprocess.TimeoutExpired:
            alive = True
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        err.seek(0)
        return alive, err.read()


# --- kills at seeded random times ----------------------------------------------------------------

def kill_commands(work: Path, layout, make_scene) -> dict[str, dict]:
    """Name -> the command, its output folder, how to re-run it and compare it."""
    root = work / "kills" / "root"
    if not (root / "done").exists():
        shutil.rmtree(root, ignore_errors=True)
        make_scene(layout, root, frames=12)
        (root / "done").write_text("")
    p2data = bin_of("p2data")
    b = work / "kills"

    def build(out, *extra):
        return [p2data, *layout.args(root, out), "--frames-per-shard", "5", "-q", *extra]

    shards = b / "clean" / "build-w1"
    cmds = {
        "build-pairs (1 worker)": dict(cmd=lambda o: build(o), env={}),
        "build-pairs (1 worker, no threads)": dict(cmd=lambda o: build(o),
                                                   env={"P2DATA_BUILD_THREADS": "0"}),
        "build-pairs (2 workers)": dict(cmd=lambda o: build(o, "--workers", "2"), env={}),
        "build-pairs (Ray)": dict(cmd=lambda o: build(o, "--executor", "ray", "--workers",
                                                      "2"), env={}, ray=True),
        "export": dict(cmd=lambda o: [p2data, "export", "--to", "p2net", "--shards",
                                      str(shards / "synth"), "--out", str(o)], env={},
                       compare=same_files, needs=shards),
        "report": dict(cmd=lambda o: [p2data, "report", str(shards), "--out", str(o)], env={},
                       compare=same_files, needs=shards),
        "p2net-train": dict(cmd=lambda o: [bin_of("p2net-train"), "--shards",
                                           str(shards / "synth"), "--steps", "12",
                                           "--checkpoint-every", "2", "--out", str(o),
                                           "--preset", "cpu", "--crop", "64", "--crop-points",
                                           "--width", "8", "--pixel-width", "8",
                                           "--first-voxel", "0.015", "--seed", "5", "-q"],
                            env={}, compare=same_weights, needs=shards, train=True),
    }
    return cmds


def same_weights(out: Path, clean: Path) -> list[str]:
    import torch

    from p2net.train.checkpoints import load_checkpoint

    a, b = load_checkpoint(out / "last.pt")["model"], load_checkpoint(clean / "last.pt")["model"]
    if a.keys() != b.keys():
        return ["the resumed run's weights have other keys"]
    bad = [k for k in a if not torch.equal(a[k], b[k])]
    return [f"weights differ from the clean run's: {bad[:3]}"] if bad else []


def train_rerun(cmd: list[str], out: Path) -> list[str]:
    """How a user re-runs a killed training: --resume when a checkpoint was written, the same
    command otherwise (into a fresh folder when the kill left only a started one)."""
    if (out / "last.pt").exists():
        return [*cmd, "--resume"]
    shutil.rmtree(out, ignore_errors=True)
    return cmd


def ray_stop() -> None:
    subprocess.run([bin_of("ray"), "stop", "--force"], capture_output=True, env=ENV)


def kills_class(work: Path, sizes: dict, seed: int, layout, make_scene) -> dict:
    """kill -9 of each command at times drawn from ``seed``; the re-run equals a clean run."""
    records = []
    commands = kill_commands(work, layout, make_scene)
    chosen = sizes.get("kill_commands")  # None: every command
    unknown = sorted(set(chosen or ()) - set(commands))
    if unknown:
        raise ValueError(f"kill_commands: no such command {unknown} (of {sorted(commands)})")
    for name, c in commands.items():
        n = sizes["ray_kills"] if c.get("ray") else sizes["kills"]
        if n == 0 or (chosen is not None and name not in chosen):
            continue
        clean = work / "kills" / "clean" / slug(name)
        if "needs" in c and not (c["needs"] / "manifest.json").exists():
            clean_run(kill_commands(work, layout, make_scene)["build-pairs (1 worker)"]["cmd"](
                c["needs"]), c["needs"])
        timing = clean.parent / f"{slug(name)}.seconds"
        if not timing.exists():
            timing.write_text(f"{clean_run(c['cmd'](clean), clean, c['env']).seconds:.3f}")
        t_clean = float(timing.read_text())
        rng = random.Random(f"{seed}:{name}")
        for _ in range(n):
            at = rng.uniform(0.0, t_clean)
            out = work / "kills" / "case"
            shutil.rmtree(out, ignore_errors=True)
            alive, err = killed(c["cmd"](out), at, c["env"])
            if c.get("ray"):
                ray_stop()
            v = [x for x in shards_valid(out) if not x.startswith("invalid shard .")]
            rerun = train_rerun(c["cmd"](out), out) if c.get("train") else c["cmd"](out)
            r = run(rerun, env=c["env"])
            if c.get("ray"):
                ray_stop()
            v += judge_exit(r, ()) + ([f"re-run exit {r.rc}: {ERROR(r.err)}"] if r.rc else [])
            v += stale_files(out)
            if r.rc == 0:
                v += c.get("compare", same_build)(out, clean)
            v = [x for x in v if x != "finished before the kill"]
            records.append({"command": name, "case": f"{name}: kill at {at:.2f} s of "
                            f"{t_clean:.2f}", "killed_at_s": round(at, 3),
                            "outcome": ("equal" if alive else "finished before the kill")
                            if not v else "differs", "violations": v, "was_running": alive})
    return {"cases": records}


def slug(name: str) -> str:
    return "".join(ch if ch.isalnum() else "-" for ch in name).strip("-")


# --- two at once -------------------------------------------------------------------------------

def concurrent_class(work: Path, sizes: dict, seed: int, layout, make_scene) -> dict:
    """Two builds into one --out, a trainer reading a folder while shards land, two exports
    into one folder; each ``sizes['concurrent']`` times with start offsets from ``seed``."""
    cmds = kill_commands(work, layout, make_scene)
    build = cmds["build-pairs (1 worker)"]["cmd"]
    clean = work / "kills" / "clean" / slug("build-pairs (1 worker)")
    if not (clean / "manifest.json").exists():
        clean_run(build(clean), clean)
    shards = cmds["export"]["needs"]  # what the exports read (made by kills, when it ran)
    if not (shards / "manifest.json").exists():
        clean_run(build(shards), shards)
    rng = random.Random(f"{seed}:concurrent")
    records = []
    for k in range(sizes["concurrent"]):
        records.append(two_builds(work, build, clean, rng.uniform(0, 1.0), k))
        records.append(build_and_train(work, layout, make_scene, k))
        records.append(two_exports(work, cmds["export"]["cmd"], rng.uniform(0, 0.5), k))
    return {"cases": records}


def both(a: list[str], b: list[str], offset_s: float) -> tuple[Ran, Ran]:
    res: dict[str, Ran] = {}
    t = threading.Thread(target=lambda: res.__setitem__("a", run(a)))
    t.start()
    time.sleep(offset_s)
    res["b"] = run(b)
    t.join()
    return res["a"], res["b"]


def two_builds(work: Path, build, clean: Path, offset_s: float, k: int) -> dict:
    out = work / "concurrent" / "two-builds"
    shutil.rmtree(out, ignore_errors=True)
    a, b = both(build(out), build(out), offset_s)
    v = judge_exit(a, ("another build",)) + judge_exit(b, ("another build",))
    if a.rc and b.rc:
        v.append("neither build finished")
    for r in (a, b):
        if r.rc == 2 and "pid" not in ERROR(r.err):
            v.append(f"the refusal names no holder: {ERROR(r.err)}")
    # the refused one never wrote: the folder equals one clean build
    v += stale_files(out) + same_build(out, clean) + manifest_vs_disk(out)
    return {"case": f"two builds into one --out, the second {offset_s:.2f} s later",
            "outcome": f"exits {a.rc}, {b.rc}", "violations": v}


def build_and_train(work: Path, layout, make_scene, k: int) -> dict:
    """A trainer started on a folder while a build writes shards into it: it reads complete
    shards only (each it records is valid and is the one the build left)."""
    root = work / "kills" / "root"
    out = work / "concurrent" / "landing"
    shutil.rmtree(out, ignore_errors=True)
    builder = subprocess.Popen([bin_of("p2data"), *layout.args(root, out), "--frames-per-shard",
                                "5", "-q"], stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE, text=True, env=ENV, cwd=REPO)
    deadline = time.monotonic() + 300
    while not list((out / "synth").glob("*.h5")) and time.monotonic() < deadline:
        time.sleep(0.05)
    run_dir = work / "concurrent" / "landing-run"
    shutil.rmtree(run_dir, ignore_errors=True)
    t = run([bin_of("p2net-train"), "--shards", str(out / "synth"), "--steps", "2", "--out",
             str(run_dir), "--preset", "cpu", "--crop", "64", "--crop-points", "--width", "8",
             "--pixel-width", "8", "--first-voxel", "0.015", "-q"])
    builder.wait()
    b_err = builder.stderr.read()
    v = judge_exit(Ran(builder.returncode, "", b_err, 0), ()) + judge_exit(t, ("synth",))
    used = []
    if t.rc == 0:
        from p2net.train.checkpoints import load_checkpoint

        ck = load_checkpoint(run_dir / "last.pt")
        used = trained_on(ck)
        now = snapshot(out)
        from p2data import schema

        for path, digest in used:
            rel = Path(path).relative_to(out).as_posix() if Path(path).is_absolute() else path
            if rel not in now:
                v.append(f"trained on {rel}, which the build did not leave")
            elif digest and schema.content_hash(out / rel) != digest:
                v.append(f"trained on a {rel} other than the complete one")
    return {"case": "p2net-train on a folder while build-pairs writes into it",
            "outcome": f"trainer exit {t.rc}, {len(used)} shards", "violations": v}


def trained_on(ck: dict) -> list[tuple[str, str]]:
    """(path, content hash) of the shards a checkpoint records it trained on."""
    return [(s["path"], s["content_hash"]) for s in ck["trained_on"]["shards"]]


def two_exports(work: Path, export, offset_s: float, k: int) -> dict:
    out = work / "concurrent" / "two-exports"
    clean = work / "kills" / "clean" / slug("export")
    if not clean.exists():
        clean_run(export(clean), clean)
    shutil.rmtree(out, ignore_errors=True)
    a, b = both(export(out), export(out), offset_s)
    v = judge_exit(a, (out.name,)) + judge_exit(b, (out.name,))
    if a.rc and b.rc:
        v.append("neither export finished")
    v += stale_files(out) + same_files(out, clean)
    return {"case": f"two exports into one folder, the second {offset_s:.2f} s later",
            "outcome": f"exits {a.rc}, {b.rc}", "violations": v}


# --- resources -----------------------------------------------------------------------------------

def tree_rss_mb(pid: int) -> float:
    """Resident memory of ``pid`` and all its descendants, MB (from /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            fields = stat.rsplit(")", 1)[1].split()
            children.setdefault(int(fields[1]), []).append(int(d.name))
            rss[int(d.name)] = int(fields[21]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        total += rss.get(p, 0)
        todo += children.get(p, [])
    return total / 2**20


def peak_memory(cmd: list[str], env: dict | None = None) -> tuple[Ran, float]:
    """Run ``cmd`` and sample its process tree's resident memory every 50 ms."""
    t0 = time.monotonic()
    with tempfile.TemporaryFile("w+") as err:
        p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, cwd=REPO,
                             env={**ENV, **(env or {})})
        peak = 0.0
        while p.poll() is None:
            peak = max(peak, tree_rss_mb(p.pid))
            time.sleep(0.05)
        err.seek(0)
        return Ran(p.returncode, "", err.read(), time.monotonic() - t0), peak


def resources_class(work: Path, sizes: dict, seed: int, layout, make_scene) -> dict:
    records = []
    if sizes["resource_frames"]:
        records += memory_cases(work, sizes, layout)
    records += disk_full_cases(work, sizes, seed, layout, make_scene)
    return {"cases": records}


def memory_cases(work: Path, sizes: dict, layout) -> list[dict]:
    n = sizes["resource_frames"]
    root = work / "resources" / "root"
    if not (root / "done").exists():
        shutil.rmtree(root, ignore_errors=True)
        r = run([bin_of("p2data"), "synth", "--out", str(root), "--num-sequences", "2",
                 "--num-test-sequences", "1", "--frames-per-sequence", str(n), "-q"],
                timeout=3600)
        assert r.rc == 0, r.err[-2000:]
        (root / "done").write_text("")
    records = []
    for workers in (1, 2):
        out = work / "resources" / f"build-w{workers}"
        shutil.rmtree(out, ignore_errors=True)
        r, peak = peak_memory([bin_of("p2data"), *layout.args(root, out), "--workers",
                               str(workers), "-q"])
        records.append({"case": f"build-pairs, {n}-frame sequences x2, {workers} worker(s)",
                        "outcome": f"peak {peak:.0f} MB, {r.seconds:.0f} s",
                        "peak_rss_mb": round(peak, 1), "seconds": round(r.seconds, 1),
                        "violations": judge_exit(r, ()) + ([f"exit {r.rc}"] if r.rc else [])})
    out = work / "resources" / "build-w1"
    run_dir = work / "resources" / "run"
    # the recipe p2net-train picks for these shards on this machine (cpu-half at 1.5 cm)
    r = run([bin_of("p2net-train"), "--shards", str(out / "synth/seq-01.h5"), "--steps", "1",
             "--out", str(run_dir), "-q"], timeout=1800)
    assert r.rc == 0, r.err[-2000:]
    test = sorted((out / "synth").glob("seq-02*.h5"))
    r, peak = peak_memory([bin_of("p2net-eval"), "--shards", *map(str, test[:1]),
                           "--checkpoint", str(run_dir / "last.pt"), "--max-pairs",
                           str(sizes["eval_pairs"]), "--device", "cpu"])
    records.append({"case": f"p2net-eval, {sizes['eval_pairs']} pairs (the network "
                    "p2net-train picks for 1.5 cm shards on a CPU)",
                    "outcome": f"peak {peak:.0f} MB, {r.seconds:.0f} s",
                    "peak_rss_mb": round(peak, 1), "seconds": round(r.seconds, 1),
                    "violations": judge_exit(r, ()) + ([f"exit {r.rc}"] if r.rc else [])})
    return records


def tmpfs(path: Path, size_bytes: int) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(path)],
                       capture_output=True)
    return r.returncode == 0


def disk_full_cases(work: Path, sizes: dict, seed: int, layout, make_scene) -> list[dict]:
    """A build whose --out is a filesystem that fills at a byte drawn from ``seed``
    (a small tmpfs; where mounting is not allowed, a per-process file-size limit)."""
    cmds = kill_commands(work, layout, make_scene)
    build = cmds["build-pairs (1 worker)"]["cmd"]
    clean = work / "kills" / "clean" / slug("build-pairs (1 worker)")
    if not (clean / "manifest.json").exists():
        clean_run(build(clean), clean)
    total = sum(p.stat().st_size for p in clean.rglob("*") if p.is_file())
    rng = random.Random(f"{seed}:disk")
    records = []
    for _ in range(sizes["disk_points"]):
        limit = rng.randint(4096, total)
        mnt = work / "resources" / "disk"
        used_tmpfs = tmpfs(mnt, limit)
        out = mnt / "out"
        preexec = None if used_tmpfs else _fsize_limit(limit)
        r = run(build(out), preexec=preexec)
        v = judge_exit(r, (out.name, "synth"))
        if r.rc == 0:
            v += same_build(out, clean)
        v += stale_files(out) + [x for x in shards_valid(out)]
        kept = snapshot(out)
        # then room again: the re-run resumes to the clean build, keeping what was complete
        resumed = work / "resources" / "disk-resumed" / "out"
        shutil.rmtree(resumed.parent, ignore_errors=True)
        if out.exists():
            copy_tree(out, resumed)
            m = resumed / "manifest.json"
            if m.exists():
                m.write_text(m.read_text().replace(str(out), str(resumed)))
        if used_tmpfs:
            subprocess.run(["umount", str(mnt)], capture_output=True)
        else:
            shutil.rmtree(mnt, ignore_errors=True)
        r2 = run(build(resumed))
        v += judge_exit(r2, ()) + ([f"re-run exit {r2.rc}"] if r2.rc else [])
        if r2.rc == 0:
            v += same_build(resumed, clean)
        records.append({"case": f"disk full at {limit} of {total} bytes "
                        f"({'tmpfs' if used_tmpfs else 'RLIMIT_FSIZE'})",
                        "outcome": "refused" if r.rc == 2 else f"exit {r.rc}",
                        "error": ERROR(r.err), "complete_shards_kept": len(kept),
                        "violations": v})
    return records


def _fsize_limit(limit: int):
    def apply():
        import resource

        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return apply


# --- the same bytes under other BLAS kernels -----------------------------------------------------

#: The kernels compared: OpenBLAS's own choice on this CPU, an FMA core, cores without FMA,
#: and the numpy reference of our compiled kernels (on a core without FMA too).
KERNEL_ENVS = {"default (OpenBLAS's own choice)": {},
               "Haswell (FMA)": {"OPENBLAS_CORETYPE": "Haswell"},
               "Prescott (SSE3, no FMA)": {"OPENBLAS_CORETYPE": "Prescott"},
               "P2DATA_KERNELS=numpy": {"P2DATA_KERNELS": "numpy"},
               "numpy + Prescott": {"P2DATA_KERNELS": "numpy", "OPENBLAS_CORETYPE": "Prescott"},
               "an old CPU (numpy SIMD x86-64-v2 only, numba generic, Prescott)": {
                   "NPY_DISABLE_CPU_FEATURES": "X86_V3 X86_V4 AVX512_ICL",
                   "NUMBA_CPU_NAME": "generic", "OPENBLAS_CORETYPE": "Prescott"}}
#: The long run's (each a full bench/content_hashes.py set); the short one builds one scene.
LONG_KERNELS = ("default (OpenBLAS's own choice)", "Haswell (FMA)", "Prescott (SSE3, no FMA)",
                "numpy + Prescott",
                "an old CPU (numpy SIMD x86-64-v2 only, numba generic, Prescott)")


#: Prints the core OpenBLAS (numpy's scipy-openblas, DYNAMIC_ARCH) chose in this process.
CORENAME = ("import ctypes, glob, os, numpy\n"
            "libs = glob.glob(os.path.join(os.path.dirname(numpy.__file__), '..', 'numpy.libs',"
            " 'libscipy_openblas*.so'))\n"
            "if libs:\n"
            "    f = ctypes.CDLL(libs[0]).scipy_openblas_get_corename64_\n"
            "    f.restype = ctypes.c_char_p\n"
            "    print(f().decode())\n"
            "else:\n"
            "    print('not scipy-openblas')\n")


def bytes_class(work: Path, sizes: dict, seed: int, layout, make_scene) -> dict:
    """bench/content_hashes.py's builds (long) or one build (short) under each kernel."""
    records, ref = [], None
    # short: OpenBLAS's choice and a core without FMA (tests/test_fault_regressions.py
    # builds real frames under Haswell, Prescott and P2DATA_KERNELS=numpy)
    names = ("default (OpenBLAS's own choice)", "Prescott (SSE3, no FMA)") \
        if sizes.get("short_bytes") else LONG_KERNELS
    envs = {k: KERNEL_ENVS[k] for k in names}
    for name, env in envs.items():
        d = work / "bytes" / slug(name)
        shutil.rmtree(d, ignore_errors=True)
        core = run([sys.executable, "-c", CORENAME], env=env)
        if sizes.get("short_bytes"):
            root = work / "kills" / "root"
            if not (root / "done").exists():
                kill_commands(work, layout, make_scene)
            r = run([bin_of("p2data"), *layout.args(root, d / "out"), "-q"], env=env)
            assert r.rc == 0, r.err[-2000:]
            from p2data import schema

            got = {p.relative_to(d / "out").as_posix(): schema.content_hash(p)
                   for p in sorted((d / "out").rglob("*.h5"))}
        else:
            r = run([sys.executable, str(REPO / "bench/content_hashes.py"), "--work", str(d),
                     "--out", str(d / "hashes.json")], env=env, timeout=3600)
            assert r.rc == 0, r.err[-2000:]
            got = json.loads((d / "hashes.json").read_text())
        ref = ref or got
        diff = sorted(k for k in set(ref) | set(got) if ref.get(k) != got.get(k))
        records.append({"case": name, "blas_core": core.out.strip(), "shards": len(got),
                        "outcome": "equal" if not diff else f"{len(diff)} differ",
                        "violations": [f"content hash of {k} differs from the default's"
                                       for k in diff]})
    return {"cases": records}


# --- the soak ------------------------------------------------------------------------------------

def soak_actions(root: Path, out: Path, rng: random.Random, layout) -> tuple[str, list[str],
                                                                            dict, float | None]:
    """One soak step: (what, command, env, kill after seconds or None)."""
    preset = rng.choice(["p2net", "p2net", "cpu", "cross"])
    split = rng.choice(["all", "train", "test"])
    args = [bin_of("p2data"), "build-pairs", "--root", str(root), "--dataset", layout.dataset,
            "--scene", layout.scene, "--split", split, "--out", str(out), "--preset", preset,
            "-q"]
    what = f"{preset} {split}"
    if rng.random() < 0.3:
        fps = rng.choice([5, 10])
        args += ["--frames-per-shard", str(fps)]
        what += f" {fps}/shard"
    if rng.random() < 0.2:
        seq = rng.choice(["seq-01", "seq-02"])
        args += ["--sequences", seq]
        what += f" {seq}"
    if rng.random() < 0.1:
        args.append("--overwrite")
        what += " overwrite"
    env = {}
    if rng.random() < 0.2:
        args += ["--workers", "2"]
        what += " 2 workers"
    if rng.random() < 0.1:
        env = {"P2DATA_BUILD_THREADS": "0"}
    kill = rng.uniform(0.5, 6.0) if rng.random() < 0.25 else None
    return what + (f" killed at {kill:.1f} s" if kill else ""), args, env, kill


def soak_class(work: Path, sizes: dict, seed: int, layout, make_scene) -> dict:
    """Consecutive builds, resumes, partial kills and config changes into one --out; then
    inspect --verify on every shard and the manifest against the disk."""
    root = work / "kills" / "root"
    if not (root / "done").exists():
        kill_commands(work, layout, make_scene)
    out = work / "soak" / "out"
    shutil.rmtree(out, ignore_errors=True)
    rng = random.Random(f"{seed}:soak")
    records = []
    for k in range(sizes["soak"]):
        what, cmd, env, kill = soak_actions(root, out, rng, layout)
        if kill is not None:
            killed(cmd, kill, env)
            v = [x for x in shards_valid(out)]
        else:
            r = run(cmd, env=env)
            v = judge_exit(r, (out.name, "synth", "--overwrite", "--split"))
            v += stale_files(out) + manifest_vs_disk(out) if r.rc == 0 else stale_files(out)
            what += f" -> exit {r.rc}" + (f" ({ERROR(r.err)[:120]})" if r.rc else "")
        records.append({"case": f"{k}: {what}", "outcome": "ok" if not v else "violation",
                        "violations": v})
    final = []
    for p in sorted(out.rglob("*.h5")):
        r = run([bin_of("p2data"), "inspect", "--verify", str(p)])
        if r.rc != 0:
            final.append(f"inspect --verify {p.relative_to(out)}: exit {r.rc} {ERROR(r.err)}")
    final += manifest_vs_disk(out)
    records.append({"case": "after the soak: inspect --verify on every shard, the manifest "
                    "against the disk", "outcome": f"{len(list(out.rglob('*.h5')))} shards",
                    "violations": final})
    return {"cases": records}


CLASSES_RUN = {"kills": kills_class, "concurrent": concurrent_class,
               "resources": resources_class, "bytes": bytes_class, "soak": soak_class}
