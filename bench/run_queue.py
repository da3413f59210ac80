"""Long bench runs one at a time in the background, each from its own git worktree at a fixed
commit, each result committed as it lands (so a lost machine loses at most the run under way).

    nohup python bench/run_queue.py --data DATA --work WORK [--jobs bench/queue.jobs] &

The jobs file holds one job a line, ``NAME COMMIT SCRIPT ARGS...`` (``#`` starts a comment):

    cpu-s0 1a2b3c4 bench/learn_bench.py --variants cpu --seed 0 --steps 1300 --views b,c

For each job in order whose result file ``bench/results/NAME.json`` is not yet in this
checkout, the queue checks COMMIT out into WORK/trees/COMMIT (``git worktree add
--detach``), runs ``python SCRIPT ARGS --data DATA --work WORK/shared --result R`` there with
that worktree's own code first on PYTHONPATH (edits made here meanwhile change no run) and
2 torch / OpenMP threads, then writes bench/results/NAME.json (the job's name, commit,
command, machine figures, start, end and the script's results) and commits that file alone
(``git commit -- PATH``: whatever else is staged here stays staged). The jobs file is read
again after every job, so jobs can be appended while the queue runs. A job that fails is
logged (WORK/logs/NAME.log), recorded in WORK/failed.txt and not retried by this queue
process. ``--list`` prints each job's state and exits.

Shards are built once under WORK/shared and reused by every job (learn_bench builds what is
missing). Two bench processes slow each other; this queue never starts a second one, and a
timing bench run beside it should pause it (``kill -STOP`` / ``-CONT`` the job's process
group, whose id is in WORK/running.pid).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent


def read_jobs(path: Path) -> list[tuple[str, str, list[str]]]:
    jobs = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = shlex.split(line)
        if len(parts) < 3:
            raise SystemExit(f"{path}:{n}: a job is NAME COMMIT SCRIPT [ARGS...], got {line!r}")
        jobs.append((parts[0], parts[1], parts[2:]))
    return jobs


def machine() -> dict:
    cpu = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        mem = Path("/proc/meminfo").read_text().splitlines()[0].split(":", 1)[1].strip()
    except OSError:
        pass
    try:
        import torch
        torch_v = torch.__version__
    except ImportError:
        torch_v = None
    return {"host": platform.node(), "cpu": cpu, "cores": os.cpu_count(), "memory": mem,
            "python": platform.python_version(), "torch": torch_v,
            "threads": 2, "load_at_start": os.getloadavg()[0]}


def git(*args: str, cwd: Path = HERE) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, text=True,
                          capture_output=True).stdout.strip()


def worktree(work: Path, commit: str) -> Path:
    full = git("rev-parse", "--verify", f"{commit}^{{commit}}")
    tree = work / "trees" / full[:12]
    if not (tree / ".git").exists():
        tree.parent.mkdir(parents=True, exist_ok=True)
        git("worktree", "add", "--detach", str(tree), full)
    return tree


def commit_result(path: Path, message: str, tries: int = 60) -> None:
    """Commit one file alone; retry while another git command holds the index lock."""
    rel = str(path.relative_to(HERE))
    for _ in range(tries):
        try:
            git("add", "--", rel)
            git("commit", "-q", "-m", message, "--", rel)
            return
        except subprocess.CalledProcessError as e:
            if "index.lock" not in (e.stderr or ""):
                raise
            time.sleep(5)
    raise SystemExit(f"could not commit {rel}: the git index stayed locked")


def run_job(name: str, commit: str, cmd: list[str], args, failed: set[str]) -> None:
    tree = worktree(args.work, commit)
    full = git("rev-parse", commit)
    scratch = args.work / "results" / f"{name}.json"
    scratch.parent.mkdir(parents=True, exist_ok=True)
    log = args.work / "logs" / f"{name}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, cmd[0], *cmd[1:], "--data", str(args.data),
            "--work", str(args.work / "shared"), "--result", str(scratch)]
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "2",
           "MKL_NUM_THREADS": "2"}
    started = time.time()
    info = machine()
    print(f"[queue] {name}: {' '.join(cmd)} at {full[:10]} (log {log})", flush=True)
    with log.open("w") as fh:
        proc = subprocess.Popen(argv, cwd=tree, env=env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True)
        (args.work / "running.pid").write_text(f"{proc.pid}\n")
        rc = proc.wait()
    (args.work / "running.pid").unlink(missing_ok=True)
    if rc != 0 or not scratch.exists():
        failed.add(name)
        with (args.work / "failed.txt").open("a") as fh:
            fh.write(f"{name} rc {rc} {time.strftime('%Y-%m-%d %H:%M:%S')}\n")
        print(f"[queue] {name} failed (rc {rc}); see {log}", flush=True)
        return
    out = HERE / "bench" / "results" / f"{name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {"name": name, "commit": full, "command": " ".join(cmd),
              "argv": [str(a) for a in argv[1:]], "machine": info,
              "started": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(started)),
              "finished": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime()),
              "wall_s": round(time.time() - started, 1),
              "results": json.loads(scratch.read_text())}
    tmp = out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=1) + "\n")
    tmp.replace(out)
    commit_result(out, f"bench/results/{name}.json: {' '.join(cmd)} at {full[:10]} "
                       f"({record['wall_s'] / 60:.0f} min; bench/run_queue.py)")
    print(f"[queue] {name} done in {record['wall_s'] / 60:.1f} min -> {out}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="laid out by get_real_data.sh")
    ap.add_argument("--work", type=Path, required=True, help="worktrees, shards, logs")
    ap.add_argument("--jobs", type=Path, default=HERE / "bench" / "queue.jobs")
    ap.add_argument("--list", action="store_true", help="print each job's state and exit")
    args = ap.parse_args()
    args.data, args.work = args.data.resolve(), args.work.resolve()
    failed: set[str] = set()
    if args.list:
        for name, commit, cmd in read_jobs(args.jobs):
            done = (HERE / "bench" / "results" / f"{name}.json").exists()
            print(f"{'done' if done else 'todo'}  {name}  {commit}  {' '.join(cmd)}")
        return
    while True:
        todo = [j for j in read_jobs(args.jobs) if j[0] not in failed
                and not (HERE / "bench" / "results" / f"{j[0]}.json").exists()]
        if not todo:
            print("[queue] nothing left to run", flush=True)
            return
        run_job(*todo[0], args, failed)


if __name__ == "__main__":
    main()
