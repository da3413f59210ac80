"""Published results beside ours, under 2D3D-MATR's protocol (``p2net-eval --protocol matr
--published``, ``--chart``): the per-scene rows of data_manifests/published.json (with where
each was read and the training budget its source states), ours grouped the same way (per
7-Scenes scene, per RGB-D Scenes v2 sequence), the mean over those groups, and a bar chart.
"""

from __future__ import annotations

import json
from collections import defaultdict
from importlib import resources
from pathlib import Path

import numpy as np

from p2data import schema
from p2data.errors import InputError

#: The metrics the published tables give, in their order, and their short names.
PUBLISHED_METRICS = {"inlier_ratio": "IR", "feature_matching_recall": "FMR",
                     "registration_recall": "RR"}


def published_tables() -> dict:
    """data_manifests/published.json, parsed."""
    text = resources.files("p2data_manifests").joinpath("published.json").read_text("utf-8")
    return json.loads(text)


def benchmark_of(rows: list[dict]) -> tuple[str | None, bool]:
    """The published benchmark whose source the evaluated pairs come from (None: none),
    and whether they are a look-alike of it (a synthetic scene in its layout) rather than
    its own frames."""
    datasets = {str(r.get("dataset")) for r in rows}
    sources = {schema.source_of(d) for d in datasets}
    for name, bench in published_tables()["benchmarks"].items():
        if bench["dataset"] in sources:
            return name, bench["dataset"] not in datasets
    return None, False


def ours_by_group(rows: list[dict], group_by: str, units: list[str]) -> dict[str, dict]:
    """Our per-pair rows as the published table groups them: metric -> unit -> percent,
    with "mean" the mean over the units we have (each counting once)."""
    by: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by[str(r.get(group_by))].append(r)
    out: dict[str, dict] = {}
    for m in PUBLISHED_METRICS:
        vals = {u: 100 * float(np.mean([r[m] for r in by[u]])) for u in units if by.get(u)}
        vals["mean"] = float(np.mean(list(vals.values()))) if vals else float("nan")
        out[m] = vals
    out["pairs"] = {u: len(by[u]) for u in units if by.get(u)}
    return out


def published_beside(results: dict) -> dict | None:
    """The published rows and ours (every evaluated model) on the same units; None when the
    pairs are of no published benchmark's dataset."""
    rows_any = [r for rows in results["pairs"].values() for r in rows]
    name, look_alike = benchmark_of(rows_any)
    if name is None:
        return None
    bench = published_tables()["benchmarks"][name]
    units = list(bench["columns"].values())
    ours = {model: ours_by_group(rows, bench["group_by"], units)
            for model, rows in results["pairs"].items()}
    missing = [u for u in units if not any(u in o["pairs"] for o in ours.values())]
    return {"benchmark": name, "source": bench["source"], "columns": bench["columns"],
            "group_by": bench["group_by"], "published": bench["methods"], "ours": ours,
            "ours_budget": results.get("budget"), "units_not_evaluated": missing,
            "look_alike": look_alike,
            "note": "ours: the mean over the units evaluated here; the published mean is over "
                    "all of them" if missing else "ours: the mean over the same units"}


def format_published(results: dict) -> str:
    """The published rows and ours, one line per metric and method, in percent."""
    pub = results["published"]
    if not pub:
        return "published rows: none for these pairs' dataset (7-Scenes, RGB-D Scenes v2)"
    heads = list(pub["columns"])
    units = list(pub["columns"].values())
    width = max(len(m) for m in list(pub["published"]) + list(pub["ours"])) + 8
    lines = [f"published beside ours ({pub['benchmark']}, protocol matr, %):",
             f"{'method':<{width}} {'':<4} " + " ".join(f"{h:>8}" for h in heads)
             + f" {'mean':>8}"]
    for m, short in PUBLISHED_METRICS.items():
        for method, vals in pub["published"].items():
            lines.append(f"{method:<{width}} {short:<4} " + " ".join(
                f"{vals[m].get(u, float('nan')):>8.1f}" for u in units)
                + f" {vals[m]['mean']:>8.1f}")
        for model, vals in pub["ours"].items():
            lines.append(f"{'ours: ' + model:<{width}} {short:<4} " + " ".join(
                f"{vals[m][u]:>8.1f}" if u in vals[m] else f"{'-':>8}" for u in units)
                + f" {vals[m]['mean']:>8.1f}")
    for method, vals in pub["published"].items():
        lines.append(f"budget of {method}: {vals['budget']}")
    lines.append(f"budget of ours: {pub.get('ours_budget') or 'not recorded'}")
    if pub.get("look_alike"):
        lines.append(f"ours: SYNTHETIC pairs in {pub['benchmark']}'s layout, not its frames: "
                     "a check of the chain, not a result beside the published rows")
    if pub["units_not_evaluated"]:
        lines.append(f"not evaluated here: {', '.join(pub['units_not_evaluated'])} ({pub['note']})")
    lines.append(f"source: {pub['source']}")
    return "\n".join(lines)


def draw_chart(results: dict, path: Path) -> Path:
    """A PNG of IR, FMR and RR per unit and mean: the published methods' bars beside ours."""
    pub = results.get("published")
    if not pub:
        raise InputError(f"--chart {path}: these pairs are of no published benchmark's "
                         "source (7-Scenes, RGB-D Scenes v2): nothing to draw beside")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as e:
        raise InputError(f"--chart {path} needs matplotlib: pip install matplotlib") from e
    units = list(pub["columns"].values()) + ["mean"]
    labels = list(pub["columns"]) + ["mean"]
    series = [(m, v) for m, v in pub["published"].items()] + \
        [(f"ours: {m}", v) for m, v in pub["ours"].items()]
    fig, axes = plt.subplots(len(PUBLISHED_METRICS), 1, figsize=(max(8, len(units) * 1.4), 9),
                             sharex=True)
    width = 0.8 / max(1, len(series))
    x = np.arange(len(units))
    for ax, (m, short) in zip(axes, PUBLISHED_METRICS.items(), strict=True):
        for i, (name, vals) in enumerate(series):
            ys = [vals[m].get(u, np.nan) for u in units]
            ax.bar(x + (i - (len(series) - 1) / 2) * width, ys, width, label=name)
        ax.set_ylabel(f"{short} (%)")
        ax.set_ylim(0, 100)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title(f"{pub['benchmark']}, protocol matr (2D3D-MATR's)"
                      + (" - ours on SYNTHETIC look-alike pairs" if pub.get("look_alike")
                         else ""))
    axes[-1].set_xticks(x, labels)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
