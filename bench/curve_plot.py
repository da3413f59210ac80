"""A learning curve from committed results: IR, keypoint repeatability and registration
recall against training steps, the learned detector beside random keypoints on the same
descriptors, one line per kind of test view.

    python bench/curve_plot.py bench/results/i51-cpu-x8-curve.json [MORE.json ...] \\
        --png docs/img/cpu-x8-curve.png

Each file is a bench/run_queue.py result of bench/learn_bench.py (``--curve``: several
points) or a list of such variant results. Prints the numbers it plots as a markdown
table, with the detector's margin over random keypoints.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

METRICS = (("inlier_ratio", "IR"), ("keypoint_repeatability", "KRep"),
           ("registration_recall", "RR"))
VIEWS = {"b": "(b) far TUM", "c": "(c) 7-Scenes"}


def load(paths: list[Path]) -> list[dict]:
    """The runs of the files, each with its points and a label: a queue job's variants (a
    training job: a list, labelled by the job's name, variant and seed), a queue job of
    ``--evaluate`` (checkpoints rescored: one run, labelled by the job's name; jobs that
    rescored one run's checkpoints under the same thresholds join as one series), or a
    bare list of variant results."""
    out, rescored = [], {}
    for p in paths:
        data = json.loads(p.read_text())
        name = data.get("name", p.stem) if isinstance(data, dict) else p.stem
        res = data.get("results", data) if isinstance(data, dict) else data
        if isinstance(res, dict):  # an --evaluate record: its points are one run's
            # Jobs that rescored checkpoints of one run under the same thresholds (one
            # rescoring the early points, a later one the last) are one series.
            ck = res["points"][0].get("checkpoint")
            run = str(Path(ck).parent) if ck else str(p)  # no checkpoint: its own series
            key = (run, json.dumps(res.get("thresholds", {}), sort_keys=True))
            if key in rescored:
                series = rescored[key]
                series["names"].append(name)
                series["points"] = sorted(series["points"] + res["points"],
                                          key=lambda q: q["step"])
                series["label"] = joined_label(series["names"])
                continue
            rescored[key] = {"label": name, "names": [name], "points": list(res["points"]),
                             "file": p.name}
            out.append(rescored[key])
            continue
        for r in res:
            out.append({**r, "label": f"{name} ({r['variant']} s{r.get('seed', 0)})",
                        "file": p.name})
    return out


def joined_label(names: list[str]) -> str:
    """One label for jobs joined into a series: their common name prefix (``a-spread-20k``
    and ``a-spread-40k``: ``a-spread``), else the names side by side."""
    prefix = os.path.commonprefix(names).rstrip("-_ ")
    return prefix if prefix else " + ".join(names)


def table(runs: list[dict]) -> str:
    rows = ["| run | steps | view | IR det / random | KRep det / random | RR det / random |",
            "|---|---|---|---|---|---|"]
    for r in runs:
        for p in r["points"]:
            for key, view in p["views"].items():
                det, rnd = view["trained"], view["trained (random keypoints)"]
                cells = [f"{det[m]:.3f} / {rnd[m]:.3f} ({det[m] - rnd[m]:+.3f})"
                         for m, _ in METRICS]
                rows.append(f"| {r['label']} | {p['step']} | "
                            f"{VIEWS.get(key, key)} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def plot(runs: list[dict], png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 5.2))
    drawn = set()  # random keypoints: drawn once where two runs' draws agree
    for r in runs:
        steps = [p["step"] for p in r["points"]]
        for key in r["points"][0]["views"]:
            for ax, (m, name) in zip(axes, METRICS, strict=True):
                det = [p["views"][key]["trained"][m] for p in r["points"]]
                rnd = [p["views"][key]["trained (random keypoints)"][m] for p in r["points"]]
                style = "-" if key == "b" else "--"
                ax.set_title(name)
                ax.plot(steps, det, style, marker="o",
                        label=f"{r['label']} {VIEWS.get(key, key)}: detector")
                if (key, m, tuple(steps), tuple(rnd)) in drawn:
                    continue
                # A second draw (another job: another stream or other keypoint counts) is
                # labelled as its run's: the spread between two draws is the baseline's noise.
                again = any(d[:2] == (key, m) for d in drawn)
                drawn.add((key, m, tuple(steps), tuple(rnd)))
                ax.plot(steps, rnd, style, marker="x", color="grey",
                        alpha=0.4 if again else 0.7,
                        label=f"{VIEWS.get(key, key)}: random keypoints"
                              + (f" ({r['label']}'s draws)" if again else ""))
    marks = sorted({p["step"] for r in runs for p in r["points"]})
    for ax in axes:
        ax.set_xscale("log", base=2)
        ax.set_xticks(marks, [f"{m:,}" for m in marks])
        ax.minorticks_off()
        ax.set_xlabel("training steps (log scale)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0].get_legend_handles_labels()
    rows = -(-len(labels) // 2)
    fig.legend(handles, labels, loc="lower center", ncol=2, fontsize=7, frameon=False)
    fig.suptitle("The learned detector beside random keypoints on views it never saw",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.035 * rows + 0.02, 1, 1))
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, nargs="+")
    ap.add_argument("--png", type=Path, default=None)
    args = ap.parse_args()
    runs = load(args.results)
    print(table(runs))
    if args.png is not None:
        plot(runs, args.png)
        print(f"plot: {args.png}")


if __name__ == "__main__":
    main()
