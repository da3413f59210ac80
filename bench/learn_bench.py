"""Does P2-Net learn to match views it never saw? Train on real frames, evaluate on three
kinds of test views, never mixed, beside the untrained network and random keypoints.

    bash bench/get_real_data.sh DATA
    python bench/learn_bench.py --data DATA [--train tum|7scenes] [--variants cpu,quarter]
        [--steps N] [--curve] [--work DIR] [--keypoints 2000]

Training sets and their test views (frame indices: the line of TUM's rgb.txt, 7-Scenes'
frame number; shards of 10 frames):

``--train tum`` (default): TUM RGB-D freiburg1_xyz frames 0-499.
  (a) adjacent: frames 500-529, the 30 frames right after the training ones;
  (b) far: frames 650-797, at least 150 frames from every training frame;
  (c) other source: 7-Scenes redkitchen frames 8-57 and the stairs sample (59 pairs).
``--train rooms``: TUM fr1_xyz 0-499, the whole fr1_rpy sequence and the 100 SUN3D frames
  (bench/get_real_data.sh); views (b) and (c) as ``tum`` (fr1_rpy films (b)'s desk too).
``--train 7scenes``: 7-Scenes redkitchen frames 8-39 (the earlier benchmark's training set).
  (a) adjacent: redkitchen frames 40-57 (the earlier benchmark's "held-out" frames);
  (b) far: none: the 50 public frames are too few;
  (c) other source: TUM frames 650-797.

Every view is scored with p2net-eval's metrics (IR, FMR, keypoint repeatability, recall,
RR; the untrained network and random keypoints on the same descriptors in the same run)
and with localisation (p2net-eval --localize, oracle retrieval: 5 cm / 5 deg recall and
median errors): (a) and (b) of TUM against a map of the training fragments, (c) against a
map of its own source's other frames (redkitchen 8-39 for redkitchen 40-57; TUM 500-649
for TUM 650-797), which the network never saw either.

Each variant trains the ``cpu`` preset of p2net-train with overrides. ``--curve``
evaluates the checkpoints at 1/8, 1/4, 1/2 and 1 of ``--steps`` (the run is resumed
between them, which is exact), prints one table and, with matplotlib (the ``bench``
extra), writes a PNG of the curve.

Prints markdown tables and writes WORK/learn_bench-TRAIN-VARIANTS.json.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from learn_setups import METRICS, SETUPS, SOURCES, VARIANTS, Range  # noqa: E402 (beside)

from p2data import schema
from p2data.config import BuildPairsConfig, SynthConfig
from p2data.stages.pairs import build_pairs
from p2data.synth import scene_names, synth_scene
from p2net.eval.evaluate import EvalConfig, evaluate
from p2net.eval.localize import LocalizeConfig, localize
from p2net.eval.metrics import Thresholds
from p2net.train import train
from p2net.train.checkpoints import load_checkpoint
from p2net.train.config import TrainConfig
from p2net.train.run_dir import read_metrics


def build_all(data: Path, work: Path, voxel_m: float) -> dict[str, list[Path]]:
    """10-frame shards of every source at one voxel size (built once, then reused)."""
    default = BuildPairsConfig.from_preset("p2net", root=data, scene="x",
                                         out_dir=work).voxel_size_m
    extra = {} if voxel_m == default else {"voxel_size_m": voxel_m}
    out = work / ("pairs" if voxel_m == default else f"pairs-{voxel_m * 100:g}cm")
    shards = {}
    for name, (dataset, root, scene) in SOURCES.items():
        build_pairs(BuildPairsConfig.from_preset(
            "p2net", dataset=dataset, root=data / root, scene=scene, out_dir=out / name,
            split="all", frames_per_shard=10, workers=2, **extra))
        shards[name] = schema.resolve_shards([out / name / scene])
    return shards


def build_synthetic(work: Path, voxel_m: float, scenes: int, frames: int, seed: int
                    ) -> list[Path]:
    """Shards of ``scenes`` varied synthetic rooms (one sequence of ``frames`` frames each,
    seeds ``seed`` on), built once per voxel size and reused."""
    root = work / f"synth-{scenes}x{frames}-{seed}"
    synth_scene(SynthConfig(out_dir=root, scene="room", num_scenes=scenes, variety=True,
                            layout="folder", num_sequences=1, frames_per_sequence=frames, seed=seed,
                            workers=2))
    out = work / f"pairs-synth-{scenes}x{frames}-{seed}-{voxel_m * 100:g}cm"
    paths = []
    for name, _ in scene_names(SynthConfig(out_dir=root, scene="room", num_scenes=scenes,
                                           seed=seed)):
        paths += build_pairs(BuildPairsConfig.from_preset(
            "p2net", dataset="folder", root=root, scene=name, out_dir=out, split="all",
            voxel_size_m=voxel_m, workers=2))[:-1]
    return paths


def select(shards: dict[str, list[Path]], ranges: list[Range]) -> list[Path]:
    """The shards whose frames all lie in one of the ranges."""
    out = []
    for source, a, b in ranges:
        for p in shards[source]:
            r = schema.ShardReader(p)
            lo, hi = r.attrs["frame_range"]
            r.close()
            if a <= lo and hi <= b:
                out.append(p)
    if not out:
        raise SystemExit(f"no shards in {ranges}: lay the data out with bench/get_real_data.sh")
    return out


#: Localise the test views too (``--no-localize`` leaves it out: it costs more than the
#: pair metrics, and the detector's aims are pair metrics).
LOCALIZE = True


#: Evaluation thresholds (``--threshold NAME=VALUE``; default: p2net-eval's).
THRESHOLDS = Thresholds()
#: The detection before it followed the official evaluation (``--detection before``): no
#: border, padding that never counts, no filled K, the training (max-scaled) score.
BEFORE = {"border_px": 0, "shadow_3d": "ignore", "fill_3d": False, "eval_score": "scaled"}


def score(ckpt: Path, view: dict, shards: dict, keypoints: int | None, untrained: bool,
          out: Path) -> dict:
    """Pair metrics and localisation of one checkpoint on one kind of test view."""
    pairs = select(shards, view["pairs"])
    res = evaluate(EvalConfig(shards=tuple(map(str, pairs)), checkpoint=ckpt,
                              keypoints=keypoints, compare_untrained=untrained,
                              compare_random_scores=True, out=out / "eval.json",
                              thresholds=THRESHOLDS))
    rows = {k: v["all"] for k, v in res["summary"].items()}
    if "map" not in view or not LOCALIZE:  # no frames apart from the queries to map with
        return rows
    queries = select(shards, view.get("queries", view["pairs"]))
    loc = localize(LocalizeConfig(queries=tuple(map(str, queries)),
                                  map_shards=tuple(map(str, select(shards, view["map"]))),
                                  checkpoint=ckpt, keypoints=keypoints, retrieval="oracle",
                                  compare_untrained=untrained, out=out / "localize.json"))
    for k, v in loc["summary"].items():
        rows.setdefault(k, {}).update({"loc_recall": v["all"]["recall"],
                                       "loc_median_cm": v["all"]["median_translation_cm"],
                                       "loc_queries": v["all"]["queries"]})
    return rows


def run_variant(name: str, setup: dict, shards: dict, work: Path, steps: int | None,
                keypoints: int | None, untrained: bool, curve: bool, tag: str = "",
                seed: int = 0) -> dict:
    """Train one variant to each mark (the last, or 1/8, 1/4, 1/2 and 1 of the steps with
    ``curve``) and score every view there. A run folder left by an earlier, interrupted
    process of the same command is continued, not restarted: a mark whose step-N.pt exists
    is scored without training, and training resumes from last.pt (exact) when its
    config.json is this run's."""
    run = work / f"run-{name}{tag}" if seed == 0 else work / f"run-{name}{tag}-seed{seed}"
    over = dict(VARIANTS[name])
    over.setdefault("seed", seed)
    if "weights" in setup:
        over.setdefault("source_weights", tuple(setup["weights"].items()))
    train_s = select(shards, setup["train"])
    # epochs lifted: --steps means that many steps whatever the training set's size
    base = TrainConfig.from_preset("cpu", shards=tuple(map(str, train_s)), out_dir=run,
                                   epochs=10_000, **over)
    total = steps if steps is not None else base.steps
    marks = [total // 8, total // 4, total // 2, total] if curve else [total]
    points, wall, cpu = [], 0.0, 0.0
    if not same_run(run, base):  # another command's run, or none: start afresh
        for old in [*run.glob("step-*.pt"), *run.glob("eval-*"), run / "last.pt"]:
            if old.is_dir():
                shutil.rmtree(old)
            else:
                old.unlink(missing_ok=True)
    for mark in marks:
        cfg = replace(base, steps=mark)
        ck = run / f"step-{mark}.pt"
        if not ck.exists():
            # last.pt past this mark (its step-N.pt lost) cannot go back: start again
            resume = (run / "last.pt").exists() and \
                load_checkpoint(run / "last.pt")["state"]["step"] <= mark
            cfg = replace(cfg, resume=resume, overwrite=not resume)
            if resume:
                print(f"[learn_bench] {run}: resuming from last.pt", flush=True)
            t, c = time.perf_counter(), time.process_time()
            train(cfg)
            wall += time.perf_counter() - t
            cpu += time.process_time() - c
            done = read_metrics(run)[-1]["step"]
            ck = run / f"step-{done}.pt"
            shutil.copy(run / "last.pt", ck)
        rows = [r for r in read_metrics(run) if "step_s" in r and r["step"] <= mark]
        views = {}
        for key, view in setup["views"].items():
            # The untrained network is the same at every point: scored at the first.
            views[key] = score(ck, view, shards, keypoints, untrained and not points,
                               run / f"eval-{mark}-{key}")
        points.append({"step": mark, "train_wall_s": wall, "train_cpu_s": cpu,
                       # the steps' own seconds from metrics.jsonl: the same across resumes
                       "train_step_s": step_seconds(rows),
                       "views": views})
        print(table(name, points[-1:], setup), flush=True)
    with_pairs = 0
    for p in train_s:
        with schema.ShardReader(p) as r:
            with_pairs += len(r)
    return {"variant": name, "seed": over["seed"],
            "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in over.items()},
            "train_shards": len(train_s), "train_pairs": with_pairs,
            "log": health_log(read_metrics(run)), "points": points}


def same_run(run: Path, cfg: TrainConfig) -> bool:
    """Whether ``run`` holds a run of ``cfg`` (an interrupted one, or an earlier mark of
    the same curve): its config.json equal to cfg's but for the run's own fields (steps,
    resume, overwrite)."""
    if not (run / "config.json").exists():
        return False
    old = json.loads((run / "config.json").read_text())
    new = json.loads(json.dumps(cfg.to_dict()))
    skip = {"steps", "resume", "overwrite", "out_dir", "world_size", "trained_on"}
    return all(old.get(k) == v for k, v in new.items() if k not in skip)


#: A step this many times the run's median step is a paused process (the queue stops a run
#: with SIGSTOP while something is timed; the step's wall clock holds the pause).
PAUSED = 20.0


def step_seconds(rows: list[dict]) -> float:
    """The training steps' own seconds (step and data time) from metrics.jsonl rows: the
    same however often the run was resumed, with a paused step counted at the median."""
    took = np.array([r["step_s"] + r["data_s"] for r in rows], dtype=float)
    if not len(took):
        return 0.0
    med = float(np.median(took))
    return float(np.where(took > PAUSED * med, med, took).sum())


def train_seconds(point: dict) -> float:
    """A point's training seconds: its steps' own time when recorded (a resumed run's
    process saw only the steps since its resume), else this process's wall clock."""
    return point.get("train_step_s", point["train_wall_s"])


#: Steps per row of a result's training log (the mean of each logged value over them).
LOG_WINDOW = 100


def health_log(rows: list[dict]) -> list[dict]:
    """metrics.jsonl in windows of LOG_WINDOW steps: the mean of every number the trainer
    logs (the loss parts, d_pos / d_neg, accuracy, the detector's margin and the score
    spread), and the validation rows as they are, so that runs can be read side by side
    after their folders are gone."""
    out, window = [], []
    for r in rows:
        if "step_s" not in r:
            out.append({"step": r["step"], **{k: v for k, v in r.items() if k != "step"}})
            continue
        window.append(r)
        if r["step"] % LOG_WINDOW == 0:
            keys = [k for k, v in window[0].items() if isinstance(v, (int, float))
                    and k not in ("step", "epoch")]
            out.append({"step": r["step"], **{k: float(np.nanmean([w.get(k, np.nan)
                                                                  for w in window]))
                                               for k in keys}})
            window = []
    return out


MODELS = ("trained", "trained (random keypoints)", "trained (rules, random scores)",
          "untrained")


def table(name: str, points: list[dict], setup: dict) -> str:
    head = ("| variant | steps (train min) | view | model | IR | FMR | KRep | Recall | RR | "
            "loc 5cm/5deg | loc median cm |\n|---|---|---|---|---|---|---|---|---|---|---|")
    rows = [head]
    for p in points:
        for key, view in p["views"].items():
            for model in MODELS:
                m = view.get(model)
                if not m:
                    continue
                loc = (f"{m['loc_recall']:.3f} | {m['loc_median_cm']:.1f}"
                       if "loc_recall" in m else "- | -")
                rows.append(f"| {name} | {p['step']} ({train_seconds(p) / 60:.1f}) | "
                            f"({key}) {setup['views'][key]['name']} | {model} | "
                            + " | ".join(f"{m[k]:.3f}" for k in METRICS) + f" | {loc} |")
    return "\n".join(rows)


def plot(results: list[dict], setup: dict, path: Path) -> Path | None:
    try:
        import matplotlib
    except ImportError:
        print("matplotlib is not installed (pip install 'p2data[bench]'): no plot")
        return None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in setup["views"] if k != "a"] or list(setup["views"])
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for r in results:
        x = [train_seconds(p) / 60 for p in r["points"]]
        for key in keys:
            style = "-" if key == "b" else "--"
            for ax, metric in ((axes[0], "inlier_ratio"), (axes[1], "keypoint_repeatability"),
                               (axes[2], "loc_recall")):
                y = [p["views"][key]["trained"].get(metric, float("nan")) for p in r["points"]]
                ax.plot(x, y, style, marker="o", label=f"{r['variant']} ({key})")
        for key in keys:
            y = [p["views"][key]["trained (random keypoints)"]["keypoint_repeatability"]
                 for p in r["points"]]
            axes[1].plot(x, y, ":", color="grey", label=f"random keypoints ({key})")
    for ax, title in zip(axes, ("inlier ratio", "keypoint repeatability",
                                "localisation recall (5 cm, 5 deg)"), strict=True):
        ax.set_xlabel("training time (min, 2 CPU cores)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=7)
    fig.suptitle("P2-Net on views it never saw: (b) far frames of the training sequence, "
                 "(c) another source", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def run_name(ck: Path) -> str:
    """A checkpoint's run as ``PARENT-RUN`` (e.g. ``shared-run-cpu-x8``)."""
    return f"{ck.parent.parent.name}-{ck.parent.name}"


def evaluate_only(args, setup: dict, work: Path) -> None:
    """Score given checkpoints (e.g. bench/synthetic_recipe.sh's step-N.pt) on the views of
    a setup, without training: one table, and with several a curve (its time axis: the sum
    of the run's step times up to each checkpoint, from its metrics.jsonl)."""
    cks = sorted(args.evaluate, key=lambda p: load_checkpoint(p)["state"]["step"])
    voxel = float(load_checkpoint(cks[0])["model_config"]["first_voxel_m"])
    shards = build_all(args.data, work, voxel)
    points, t = [], time.perf_counter()
    for k, ck in enumerate(cks):
        step = load_checkpoint(ck)["state"]["step"]
        rows = [r for r in read_metrics(ck.parent) if "step_s" in r and r["step"] <= step]
        # named by the run's folder and its parent: two runs' step-N.pt under one WORK
        # (the queue's WORK/shared/run-*/) must not share an eval folder
        views = {key: score(ck, view, shards, args.keypoints, k == 0,
                            work / f"eval-{run_name(ck)}-{ck.stem}-{key}")
                 for key, view in setup["views"].items()}
        took = step_seconds(rows)
        points.append({"step": step, "checkpoint": str(ck), "views": views,
                       "train_wall_s": took, "train_step_s": took,
                       "train_cpu_s": float("nan")})
        print(table(run_name(ck), points[-1:], setup), flush=True)
    name = run_name(cks[0])
    print("\n" + table(name, points, setup))
    out = work / f"learn_bench-evaluate-{name}-{args.train}.json"
    record = {"checkpoints": list(map(str, cks)), "points": points,
              "thresholds": vars(THRESHOLDS), "eval_s": time.perf_counter() - t}
    out.write_text(json.dumps(record, indent=1))
    if args.result is not None:
        args.result.parent.mkdir(parents=True, exist_ok=True)
        args.result.write_text(json.dumps(record, indent=1))
    if len(points) > 1 and args.plot:
        plot([{"variant": name, "points": points}], setup, args.plot)
        print(f"plot: {args.plot}")
    print(f"results: {out}")


def calibrate(args, setup: dict, work: Path, built: dict) -> dict[str, float]:
    """Median seconds per step (data + step) of each variant over ``args.calibrate`` steps
    after 10 warm-up steps, on this machine now (run it with nothing else running); written
    to WORK/calibration.json, which ``--steps equal`` reads."""
    times = {}
    for name in args.variants.split(","):
        over = dict(VARIANTS[name])
        voxel = TrainConfig.from_preset("cpu", shards=("x",), out_dir=work,
                                        **over).model.first_voxel_m
        shards = built.setdefault(voxel, build_all(args.data, work, voxel))
        train_s = select(shards, setup["train"])
        run = work / f"calibrate-{name}"
        train(TrainConfig.from_preset("cpu", shards=tuple(map(str, train_s)), out_dir=run,
                                      steps=10 + args.calibrate, epochs=10_000, overwrite=True,
                                      val_every=None, checkpoint_minutes=None, **over))
        rows = [r for r in read_metrics(run) if "step_s" in r and r["step"] > 10]
        times[name] = float(np.median([r["step_s"] + r["data_s"] for r in rows]))
        print(f"{name}: {times[name]:.3f} s/step", flush=True)
        shutil.rmtree(run)
    path = work / "calibration.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    path.write_text(json.dumps({**old, **times}, indent=1))
    return times


def equal_steps(work: Path, name: str, base: int) -> int:
    """Steps of a variant in the minutes ``base`` steps of the cpu preset take (from
    WORK/calibration.json)."""
    t = json.loads((work / "calibration.json").read_text())
    if "cpu" not in t or name not in t:
        raise SystemExit(f"{work / 'calibration.json'} has no step time of cpu and {name}: "
                         f"run --calibrate N --variants cpu,{name} first")
    return round(base * t["cpu"] / t[name])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, required=True, help="laid out by get_real_data.sh")
    ap.add_argument("--train", choices=list(SETUPS), default="tum")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--variants", default="cpu")
    ap.add_argument("--steps", default=None,
                    help="Training steps: N for every variant, or name=N,name=N (e.g. the "
                         "steps each variant takes in the same minutes), or `equal`: the "
                         "minutes of the cpu preset's steps, by WORK/calibration.json "
                         "[the preset's].")
    ap.add_argument("--curve", action="store_true",
                    help="Evaluate at 1/8, 1/4, 1/2 and 1 of the steps.")
    ap.add_argument("--keypoints", type=int, default=None,
                    help="K per side [default: p2net-eval's share of the input's pixels].")
    ap.add_argument("--calibrate", type=int, default=None, metavar="N",
                    help="Only time N steps of each variant (nothing else running) into "
                         "WORK/calibration.json, for --steps equal.")
    ap.add_argument("--no-localize", action="store_true",
                    help="Pair metrics only (no localisation of the test views).")
    ap.add_argument("--views", default=None,
                    help="Kinds of test views to score, e.g. b,c [default: all of the setup].")
    ap.add_argument("--plot", type=Path, default=None, help="PNG of the curve (--curve).")
    ap.add_argument("--synth-scenes", type=int, default=40,
                    help="Synthetic training rooms (--train syn...).")
    ap.add_argument("--synth-frames", type=int, default=40, help="Frames per synthetic room.")
    ap.add_argument("--synth-seed", type=int, default=1000, help="Seed of the first room.")
    ap.add_argument("--seed", type=int, default=0,
                    help="Seed of the weights, the data order and the samples (a variant "
                         "that sets one keeps it).")
    ap.add_argument("--result", type=Path, default=None,
                    help="Also write the results JSON here (bench/queue.py's result file).")
    ap.add_argument("--detection", choices=("official", "before"), default="official",
                    help="Hard detection and ranking score: the official evaluation's "
                         "(p2net-eval's default) or this project's before it followed it.")
    ap.add_argument("--threshold", action="append", default=[], metavar="NAME=VALUE",
                    help="An evaluation threshold (p2net.eval.config.Thresholds), repeated.")
    ap.add_argument("--evaluate", type=Path, nargs="+", default=None, metavar="CKPT",
                    help="Only score these checkpoints (e.g. bench/synthetic_recipe.sh's "
                         "OUT/run/step-*.pt) on the views of --train, beside the untrained "
                         "network; with several, a curve (--plot).")
    args = ap.parse_args()
    torch.set_num_threads(2)
    global LOCALIZE, THRESHOLDS
    LOCALIZE = not args.no_localize
    over = dict(BEFORE) if args.detection == "before" else {}
    kinds = {k: type(v) for k, v in vars(Thresholds()).items()}
    for item in args.threshold:
        k, _, v = item.partition("=")
        if k not in kinds:
            raise SystemExit(f"--threshold {item!r}: NAME is one of {', '.join(kinds)}")
        over[k] = (v.lower() in ("1", "true", "yes")) if kinds[k] is bool else kinds[k](v)
    THRESHOLDS = Thresholds(**over)
    work = args.work or Path(tempfile.mkdtemp(prefix="learn_bench-"))
    setup = SETUPS[args.train]
    if args.views:
        keep = args.views.split(",")
        setup = {**setup, "views": {k: v for k, v in setup["views"].items() if k in keep}}
    if args.evaluate is not None:
        evaluate_only(args, setup, work)
        return
    built: dict[float | None, dict] = {}
    if args.calibrate:
        calibrate(args, setup, work, built)
        return
    results, architectures = [], set()
    steps: dict[str, int | None] = {}
    if args.steps == "equal":
        base = TrainConfig.from_preset("cpu", shards=("x",), out_dir=work).steps
        args.steps = ",".join(f"{n}={equal_steps(work, n, base)}"
                              for n in args.variants.split(","))
        print(f"steps at equal minutes: {args.steps}", flush=True)
    for part in (args.steps or "").split(","):
        if "=" in part:
            k, v = part.split("=", 1)
            steps[k.strip()] = int(v)
        elif part.strip():
            steps = {n: int(part) for n in args.variants.split(",")}
    for name in args.variants.split(","):
        if name not in VARIANTS:
            raise SystemExit(f"unknown variant {name!r}; choose from {', '.join(VARIANTS)}")
        # The pyramid's first voxel must equal the shards' voxel size: each size has its
        # own shards, built once.
        voxel = TrainConfig.from_preset("cpu", shards=("x",), out_dir=work,
                                        **VARIANTS[name]).model.first_voxel_m
        if voxel not in built:
            built[voxel] = build_all(args.data, work, voxel)
            if any(src == "synthetic" for src, _, _ in setup["train"]):
                built[voxel]["synthetic"] = build_synthetic(
                    work, voxel, args.synth_scenes, args.synth_frames, args.synth_seed)
        arch = tuple(sorted((k, str(v)) for k, v in VARIANTS[name].items()
                            if k.startswith("model.")))
        untrained = arch not in architectures  # once per architecture
        architectures.add(arch)
        results.append(run_variant(name, setup, built[voxel], work, steps.get(name),
                                   args.keypoints, untrained, args.curve,
                                   "" if args.train == "tum" else f"-{args.train}",
                                   args.seed))
        (work / f"learn_bench-{args.train}-{args.variants}.json").write_text(
            json.dumps(results, indent=1))
    if args.result is not None:
        args.result.parent.mkdir(parents=True, exist_ok=True)
        args.result.write_text(json.dumps(results, indent=1))
    print()
    for r in results:
        print(table(r["variant"], r["points"], setup) + "\n")
    if args.curve:
        png = plot(results, setup, args.plot or work / "learning_curve.png")
        if png:
            print(f"plot: {png}")
    print(f"results: {work / f'learn_bench-{args.train}-{args.variants}.json'}")


if __name__ == "__main__":
    main()
