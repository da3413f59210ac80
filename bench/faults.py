"""Reliability in figures (issue 53): the real commands, in subprocesses, under generated
hostile input, kills at seeded random times, two at once, a disk that fills, other BLAS
kernels, and a soak; each outcome judged from outside (exit status, stderr, the files left).

    python bench/faults.py --work DIR --out bench/results/i53-faults.json     # the long run
    python bench/faults.py --work DIR --short --seed 0 --out r.json           # CI's version
    python bench/faults.py --docs docs/benchmarks.md --from bench/results/i53-faults.json

The rule every case must meet: exit 0 (a skip recorded in the manifest with its reason, or
an input that is still valid), or exit 2 with one ``error:`` line naming the file; never a
traceback, never a temporary or half-written output left behind, never an earlier build's
shards changed, and after a kill the re-run's outputs equal a clean run's. Each violation is
recorded with the case that made it (hypothesis's draw, or the seed and the kill time), so
it replays; the bench exits 1 when there is one.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from fault_inputs import Mutation, empty_sequence, kind_of, mutate  # noqa: E402 (beside)
from fault_runs import (  # noqa: E402
    CLASSES_RUN,
    ERROR,
    Ran,
    bin_of,
    copy_tree,
    judge_exit,
    manifest_vs_disk,
    run,
    shards_valid,
    snapshot,
    stale_files,
)
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import seed as hypothesis_seed
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
CLASSES = ("inputs", "shards", "kills", "concurrent", "resources", "bytes", "soak")
#: Cases per class: the long bench and CI's short, seeded version.
LONG = {"inputs": 300, "shards": 60, "kills": 30, "ray_kills": 30, "concurrent": 6,
        "disk_points": 20, "soak": 200, "resource_frames": 1000, "eval_pairs": 200}
# CI's: every class once or twice, so that the bench's code runs on every change (the figures
# are the long run's; the suite's 10-minute aim). tests/test_fault_regressions.py holds the
# plain tests of what the long runs found: the BLAS kernels on real frames, a disk that fills.
# Its kills: the 2-worker build (the pipeline with the most parts), export and report; a
# killed 1-worker build and a killed training are tests of their own in CI
# (tests/test_build_pairs.py's resume after a kill, tests/test_checkpoints.py).
SHORT = {"inputs": 2, "shards": 2, "kills": 1, "ray_kills": 0, "concurrent": 1,
         "kill_commands": ("build-pairs (2 workers)", "export", "report"),
         "short_bytes": True, "disk_points": 1, "soak": 2, "resource_frames": 0,
         "eval_pairs": 0}


# --- the source layouts hostile inputs start from --------------------------------------------

@dataclass(frozen=True)
class Layout:
    """A valid small scene of one source layout and how build-pairs reads it."""
    name: str
    dataset: str
    scene: str
    build_args: tuple[str, ...] = ()

    def args(self, root: Path, out: Path) -> list[str]:
        return ["build-pairs", "--root", str(root), "--dataset", self.dataset, "--scene",
                self.scene, "--split", "all", "--out", str(out), *self.build_args]


LAYOUTS = [Layout("7scenes", "7scenes", "synth"), Layout("7scenes-zip", "7scenes", "synth"),
           Layout("tum", "tum", "rgbd_dataset_freiburg1_xyz",
                  ("--frames-per-fragment", "1", "--frames-per-shard", "2")),
           Layout("12scenes", "12scenes", "synth"), Layout("scannet", "scannet", "synth_00"),
           Layout("scannet-sens", "scannet", "synth_00"),
           Layout("rgbdscenes", "rgbdscenes", "synth"), Layout("folder", "folder", "synth")]


def make_scene(layout: Layout, root: Path, frames: int = 6) -> None:
    """Write the layout's valid scene under ``root`` (a synthetic one, or the real TUM
    sample of tests/data)."""
    from p2data.synth.layouts import pack_7scenes_zip

    if layout.name == "tum":
        shutil.copytree(DATA / "real_tum", root)
        return
    synth_layout = "7scenes" if layout.name == "7scenes-zip" else layout.name
    r = run([bin_of("p2data"), "synth", "--out", str(root), "--layout", synth_layout,
             "--num-sequences", "2", "--frames-per-sequence", str(frames), "-q"])
    assert r.rc == 0, r.err[-2000:]
    if layout.name == "7scenes-zip":
        pack_7scenes_zip(root / "synth", root / "synth.zip")
        shutil.rmtree(root / "synth")


def prepared(work: Path, layout: Layout) -> tuple[Path, dict[str, Path]]:
    """The layout's valid scene and its clean builds (``--on-error`` fail and skip: a shard
    records the mode it was built in), made once per --work."""
    base = work / "inputs" / layout.name / "base"
    outs = {mode: base / f"out-{mode}" for mode in ("fail", "skip")}
    if not (base / "done").exists():
        shutil.rmtree(base, ignore_errors=True)
        make_scene(layout, base / "root")
        for mode, out in outs.items():
            r = run([bin_of("p2data"), *layout.args(base / "root", out), "--on-error", mode,
                     "-q"])
            assert r.rc == 0, (layout.name, r.err[-2000:])
        (base / "done").write_text("")
    return base / "root", outs


def restore(work: Path, layout: Layout, on_error: str) -> tuple[Path, Path]:
    """A fresh copy of the layout's scene and its clean build at a fixed place (so the
    build sees the same paths as the clean one and keeps what it may)."""
    src_root, outs = prepared(work, layout)
    case = work / "inputs" / layout.name / "case"
    shutil.rmtree(case, ignore_errors=True)
    copy_tree(src_root, case / "root")
    copy_tree(outs[on_error], case / "out")
    # The clean build recorded base/root: rewrite the build's paths to the copy's.
    m = case / "out" / "manifest.json"
    m.write_text(m.read_text().replace(str(src_root), str(case / "root"))
                 .replace(str(outs[on_error]), str(case / "out")))
    return case / "root", case / "out"


def dropped_names(out: Path) -> str:
    """Every dropped item the manifest records, as one text to search."""
    try:
        doc = json.loads((out / "manifest.json").read_text())
    except (OSError, ValueError):
        return ""
    return json.dumps([s.get("dropped", []) for sc in doc.get("scenes", {}).values()
                       for s in sc.values()])


def judge_input(r: Ran, m: Mutation, out: Path, before: dict[str, str], names: tuple[str, ...]
                ) -> tuple[str, list[str]]:
    """(outcome, violations) of a build on a damaged scene."""
    v = judge_exit(r, names)
    v += stale_files(out) + manifest_vs_disk(out)
    after = snapshot(out)
    if r.rc == 2:
        v += [f"earlier shard changed: {k}" for k in before if after.get(k) != before[k]]
        return "refused", v
    if r.rc != 0:
        return f"exit {r.rc}", v
    v += shards_valid(out)
    if any(n and n in dropped_names(out) for n in names):
        return "skipped", v
    if m.must_detect:
        v.append("damage accepted without a recorded skip")
    return "accepted", v


def report(record: dict) -> None:
    """Each violation as it is found (a long run shows them before it ends)."""
    for msg in record.get("violations", []):
        print(f"[faults] VIOLATION {record.get('layout', '')} {record.get('on_error', '')} "
              f"{record['case']}: {msg} | {record.get('error', '')[:300]}", flush=True)


def judged(judge) -> tuple[str, list[str]]:
    """A judge's (outcome, violations); a judge that raises (our validator on what the
    command left) is itself a violation, recorded, and the run goes on."""
    try:
        return judge()
    except Exception as e:  # noqa: BLE001 - every failure of ours is a finding to record
        return "judge raised", [f"judging raised {type(e).__name__}: {e}"]


def drawn(n: int, seed: int):
    """A case drawing its damage from hypothesis: n examples from ``seed``, generated
    only (a failing case is recorded and the run goes on, not shrunk)."""
    def wrap(case):
        return settings(max_examples=n, database=None, deadline=None,
                        phases=[Phase.generate], suppress_health_check=list(HealthCheck))(
            hypothesis_seed(seed)(given(st.data())(case)))
    return wrap


def inputs_class(work: Path, n: int, seed: int) -> dict:
    """Builds on scenes damaged by hypothesis: n examples over every layout and file kind."""
    records: list[dict] = []

    @drawn(n, seed)
    def case(data):
        layout = data.draw(st.sampled_from(LAYOUTS), label="layout")
        on_error = data.draw(st.sampled_from(["fail", "skip"]), label="on_error")
        root, out = restore(work, layout, on_error)
        m = None
        if layout.name != "7scenes-zip" and data.draw(st.integers(0, 14), label="empty") == 0:
            m = empty_sequence(root, layout.scene, data)
        m = m or mutate(root, layout.scene, data)
        before = snapshot(out)
        r = run([bin_of("p2data"), *layout.args(root, out), "--on-error", on_error, "-q"])
        names = m.names + (("synth.zip",) if layout.name == "7scenes-zip" else ())
        outcome, v = judged(lambda: judge_input(r, m, out, before, names))
        records.append({"layout": layout.name, "kind": kind_label(m), "mutation": m.name,
                        "case": m.line(), "on_error": on_error, "rc": r.rc,
                        "outcome": outcome, "error": ERROR(r.err), "violations": v})
        report(records[-1])

    case()
    return {"cases": records}


def kind_label(m: Mutation) -> str:
    return "sequence" if m.name == "empty-sequence" else (kind_of(m.file) or "?")


# --- damaged shards through every command that reads them -----------------------------------

TRAIN_ARGS = ("--preset", "cpu", "--crop", "64", "--crop-points", "--width", "8",
              "--pixel-width", "8", "--first-voxel", "0.015", "--seed", "5", "-q")
SHARD_COMMANDS = ("inspect-verify", "train", "eval", "export-p2net", "export-kapture",
                  "export-2d3dmatr")


def shard_base(work: Path) -> tuple[Path, Path]:
    """A clean 7-Scenes-layout build (its train shard seq-01, test shard seq-02) and an
    untrained-but-saved checkpoint for p2net-eval."""
    _, outs = prepared(work, LAYOUTS[0])
    out = outs["fail"]
    ckpt = work / "shards" / "run" / "last.pt"
    if not ckpt.exists():
        r = run([bin_of("p2net-train"), "--shards", str(out / "synth/seq-01.h5"), "--steps", "1",
                 "--out", str(ckpt.parent), *TRAIN_ARGS])
        assert r.rc == 0, r.err[-2000:]
    return out, ckpt


def damage_shard(path: Path, manifest: Path, data: st.DataObject) -> str:
    """One kind of damage to a shard, drawn from ``data``; returns what was done."""
    import h5py
    import numpy as np

    how = data.draw(st.sampled_from(["truncated", "flipped-byte", "dataset-missing",
                                     "wrong-dtype", "wrong-shape", "nan", "out-of-range",
                                     "attribute", "manifest-sha", "zero-bytes"]), label="how")
    if how in ("truncated", "flipped-byte", "zero-bytes"):
        raw = bytearray(path.read_bytes())
        if how == "zero-bytes":
            raw = bytearray()
        elif how == "truncated":
            raw = raw[:data.draw(st.integers(0, len(raw) - 1), label="keep")]
        else:
            i = data.draw(st.integers(0, len(raw) - 1), label="byte")
            raw[i] ^= data.draw(st.integers(1, 255), label="xor")
        path.write_bytes(bytes(raw))
        return f"{how} ({len(raw)} bytes)"
    if how == "manifest-sha":
        manifest.write_text(re.sub(r'("sha256": ")([0-9a-f]{8})',
                                   lambda g: g.group(1) + "deadbeef", manifest.read_text(),
                                   count=1))
        return "manifest sha256 lies"
    with h5py.File(path, "r+") as f:
        names: list[str] = []
        f.visititems(lambda k, o: names.append(k) if isinstance(o, h5py.Dataset) else None)
        if how == "attribute":
            key = data.draw(st.sampled_from(sorted(f.attrs)), label="attribute")
            value = data.draw(st.sampled_from(["text", -1.0, np.nan, 0]), label="value")
            f.attrs[key] = value
            return f"attribute {key} = {value!r}"
        if how in ("nan", "out-of-range"):
            want = "f" if how == "nan" else "iu"
            names = [k for k in names if f[k].dtype.kind in want and f[k].size]
        key = data.draw(st.sampled_from(sorted(names)), label="dataset")
        ds = f[key]
        if how == "dataset-missing":
            del f[key]
            return f"{key} deleted"
        arr = ds[()]
        del f[key]
        if how == "wrong-dtype":
            arr = arr.astype(np.float16 if arr.dtype.kind != "f" else np.int8)
        elif how == "wrong-shape":
            arr = arr[:-1] if len(arr) > 1 else np.concatenate([arr, arr])
        elif how == "nan":
            arr = arr.copy()
            arr.flat[data.draw(st.integers(0, arr.size - 1), label="at")] = np.nan
        else:
            arr = arr.copy()
            big = np.iinfo(arr.dtype).max
            arr.flat[data.draw(st.integers(0, arr.size - 1), label="at")] = big
        f.create_dataset(key, data=arr)
        return f"{how} {key}"


def shard_command(name: str, shard: Path, out: Path, ckpt: Path) -> list[str]:
    if name == "inspect-verify":
        return [bin_of("p2data"), "inspect", "--verify", str(shard)]
    if name == "train":
        return [bin_of("p2net-train"), "--shards", str(shard), "--steps", "2", "--out",
                str(out / "run"), *TRAIN_ARGS]
    if name == "eval":
        return [bin_of("p2net-eval"), "--shards", str(shard), "--checkpoint", str(ckpt),
                "--max-pairs", "2", "--keypoints", "64", "--device", "cpu"]
    target = name.removeprefix("export-")
    return [bin_of("p2data"), "export", "--to", target, "--shards", str(shard), "--out",
            str(out / "export")]


def shards_class(work: Path, n: int, seed: int) -> dict:
    """Damaged shards given to inspect --verify, p2net-train, p2net-eval and every export."""
    from p2data.stages.inspect import verify

    base, ckpt = shard_base(work)
    records: list[dict] = []

    @drawn(n, seed)
    def case(data):
        command = data.draw(st.sampled_from(SHARD_COMMANDS), label="command")
        c = work / "shards" / "case"
        shutil.rmtree(c, ignore_errors=True)
        copy_tree(base, c / "build")
        # train reads the train split's shard, eval the test split's (never trained on)
        shard = c / "build" / "synth" / ("seq-02.h5" if command == "eval" else "seq-01.h5")
        how = damage_shard(shard, c / "build" / "manifest.json", data)
        try:
            problems = verify(shard)
        except Exception as e:  # noqa: BLE001 - a verifier that crashes is itself a finding
            problems = [f"verify raised {type(e).__name__}: {e}"]
        r = run(shard_command(command, shard, c, ckpt), timeout=600)
        v = judge_exit(r, (shard.name,)) + stale_files(c)
        if r.rc == 0 and problems:
            v.append(f"used a damaged shard ({problems[0][:120]})")
        if r.rc == 2 and not problems:
            v.append("refused a shard the verifier finds sound")
        if r.rc == 2 and command.startswith("export") and (c / "export").exists() and \
                any((c / "export").iterdir()):
            v.append("a refused export left files in --out")
        report({"case": f"{command}: {how}", "violations": v})
        records.append({"command": command, "case": how, "rc": r.rc,
                        "outcome": "refused" if r.rc == 2 else ("accepted" if r.rc == 0 else
                                                               f"exit {r.rc}"),
                        "damaged": bool(problems), "error": ERROR(r.err), "violations": v})

    case()
    return {"cases": records}


# --- the remaining classes live in bench/fault_runs.py -----------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, help="Scratch folder (scenes, builds, cases).")
    ap.add_argument("--out", type=Path, help="Results JSON to write.")
    ap.add_argument("--short", action="store_true", help="CI's short version.")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--examples", type=int, default=None,
                    help="Override the examples of inputs and shards (a quick look).")
    ap.add_argument("--only", default=",".join(CLASSES),
                    help=f"Classes to run, comma-separated (of {', '.join(CLASSES)}).")
    ap.add_argument("--docs", type=Path, help="Regenerate this file's 'Reliability in "
                    "figures' section from --out (or --from).")
    ap.add_argument("--from", dest="source", type=Path, nargs="+",
                    help="Results to write --docs from (several: their classes merged, as "
                    "when the classes ran in two processes).")
    args = ap.parse_args()
    if args.source is None:
        if args.work is None or args.out is None:
            ap.error("--work and --out are needed to run (or --from to write --docs only)")
        doc = run_classes(args)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(summary_table(doc))
        source = args.out
    else:
        doc, source = merged(args.source), args.source[0]
        if args.out:  # the merged results, as one file
            args.out.write_text(json.dumps(doc, indent=1) + "\n")
            source = args.out
        print(summary_table(doc))
    if args.docs:
        from fault_docs import write_section

        write_section(args.docs, doc, source)
    if args.source is None and total_violations(doc):
        sys.exit(1)


def run_classes(args) -> dict:
    sizes = dict(SHORT if args.short else LONG)
    if args.examples is not None:
        sizes["inputs"] = sizes["shards"] = args.examples
    only = [c for c in args.only.split(",") if c]
    unknown = sorted(set(only) - set(CLASSES))
    if unknown:
        raise SystemExit(f"--only: unknown class {', '.join(unknown)} (of {', '.join(CLASSES)})")
    fresh_work(args.work)
    doc = {"command": " ".join(["bench/faults.py", *sys.argv[1:]]), "seed": args.seed,
           "short": args.short, "commit": commit(), "machine": machine(), "classes": {}}
    for name in only:
        t0 = time.monotonic()
        if name == "inputs":
            res = inputs_class(args.work, sizes["inputs"], args.seed)
        elif name == "shards":
            res = shards_class(args.work, sizes["shards"], args.seed)
        else:
            res = CLASSES_RUN[name](args.work, sizes, args.seed, LAYOUTS[0], make_scene)
        res["seconds"] = round(time.monotonic() - t0, 1)
        doc["classes"][name] = res
        if args.out:  # what has run so far survives a later class's crash
            args.out.write_text(json.dumps(doc, indent=1) + "\n")
        print(f"[faults] {name}: {len(res.get('cases', []))} cases, "
              f"{count_violations(res)} violations, {res['seconds']:.0f} s", flush=True)
    return doc


def merged(paths: list[Path]) -> dict:
    """One results document from several runs' (each class from the file that ran it)."""
    docs = [json.loads(p.read_text()) for p in paths]
    out = {**docs[0], "command": " ; ".join(d["command"] for d in docs), "classes": {}}
    for d in docs:
        if d["seed"] != docs[0]["seed"]:
            raise SystemExit(f"--from: runs of other seeds: {[str(p) for p in paths]}")
        for name, res in d["classes"].items():  # each class keeps the commit it ran at
            out["classes"][name] = {**res, "commit": d["commit"]}
    # the commits of the classes kept (a class run again in a later file replaces it)
    out["commit"] = ", ".join(sorted({c["commit"] for c in out["classes"].values()}))
    return out


def fresh_work(work: Path) -> None:
    """--work keeps the scenes and clean runs between invocations of the same code only:
    a clean run of other code is no baseline."""
    stamp = code_stamp()
    mark = work / "code-stamp"
    if mark.exists() and mark.read_text() != stamp:
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    mark.write_text(stamp)


def code_stamp() -> str:
    """The commit and a digest of uncommitted changes to the code (p2data, p2net, cli)."""
    with contextlib.suppress(OSError, subprocess.CalledProcessError):
        diff = subprocess.run(["git", "-C", str(REPO), "diff", "HEAD", "--", "p2data",
                               "p2net", "cli"], capture_output=True, check=True).stdout
        return f"{commit()} {hashlib.sha256(diff).hexdigest()[:16]}"
    return "unknown"


def count_violations(res: dict) -> int:
    return sum(bool(c.get("violations")) for c in res.get("cases", []))


def total_violations(doc: dict) -> int:
    return sum(count_violations(r) for r in doc["classes"].values())


def summary_table(doc: dict) -> str:
    rows = [f"{'class':<11} {'cases':>6} {'violations':>10}  outcomes"]
    for name, res in doc["classes"].items():
        outcomes = Counter(c.get("outcome", "?") for c in res.get("cases", []))
        rows.append(f"{name:<11} {len(res.get('cases', [])):>6} {count_violations(res):>10}  "
                    + ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items())))
        for c in res.get("cases", []):
            for msg in c.get("violations", []):
                rows.append(f"    VIOLATION {c.get('case', '')}: {msg}")
    return "\n".join(rows)


def commit() -> str:
    with contextlib.suppress(OSError, subprocess.CalledProcessError):
        return subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short=10", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
    return "unknown"


def machine() -> str:
    return f"{os.cpu_count()} CPUs, {sys.platform}, Python {sys.version.split()[0]}"


if __name__ == "__main__":
    main()
