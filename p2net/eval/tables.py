"""Reports of evaluation and localisation: metric means per scene, the printed tables and
the atomic JSON writer (progress lines come from :mod:`p2data.progress`)."""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from p2net.data.provenance import overlap_warning
from p2net.eval.metrics import METRICS, Thresholds
from p2net.eval.retrieval import ORACLE

#: The summary's row of the per-scene means averaged over scenes (as 2D3D-MATR's eval.py
#: and the papers since report them); "all" is the mean over all pairs.
SCENE_MEAN = "mean of scenes"


def summarize(rows: list[dict]) -> dict[str, dict]:
    """Metric means per scene, over all pairs (``all``) and of the scenes' means
    (:data:`SCENE_MEAN`, each scene counting once)."""
    by_scene: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by_scene[r["scene"]].append(r)
    out = {sc: {m: float(np.mean([r[m] for r in rs])) for m in METRICS} | {"pairs": len(rs)}
           for sc, rs in sorted(by_scene.items())}
    scenes = list(out.values())
    out["all"] = {m: float(np.mean([r[m] for r in rows])) if rows else 0.0 for m in METRICS} | {
        "pairs": len(rows)}
    out[SCENE_MEAN] = {m: float(np.mean([v[m] for v in scenes])) if scenes else 0.0
                       for m in METRICS} | {"pairs": len(rows), "scenes": len(scenes)}
    return out


def _budget(results: dict) -> str:
    """K as given, or the share of the input image's pixels and the K that gave."""
    if results.get("keypoints") is not None:
        return str(results["keypoints"])
    ks = sorted({r["keypoint_budget"] for rows in results.get("pairs", {}).values()
                 for r in rows if "keypoint_budget" in r})
    got = f" = {ks[0]}" if len(ks) == 1 else (f" = {ks[0]}-{ks[-1]}" if ks else "")
    return f"{results.get('keypoint_share', 0) * 100:g} % of the input image's pixels{got}"


def format_table(results: dict) -> str:
    """Printable table: one row per model and scene."""
    short = {"feature_matching_recall": "FMR", "inlier_ratio": "IR",
             "keypoint_repeatability": "KRep", "recall": "Recall",
             "registration_recall": "RR", "localization_accuracy": "Loc"}
    width = max([34] + [len(m) for m in results["summary"]])
    sw = max([12] + [len(sc) for scenes in results["summary"].values() for sc in scenes])
    head = f"{'model':<{width}} {'scene':<{sw}} {'pairs':>5} " + " ".join(
        f"{short[m]:>7}" for m in METRICS)
    lines = [head, "-" * len(head)]
    for model, scenes in results["summary"].items():
        for sc, vals in scenes.items():
            lines.append(f"{model:<{width}} {sc:<{sw}} {vals['pairs']:>5} "
                         + " ".join(f"{vals[m]:>7.3f}" for m in METRICS))
    th = results["thresholds"]
    proto = results.get("protocol") or {}
    name = f"protocol {proto['name']}" + (
        f" (but {', '.join(proto['departs'])})" if proto.get("departs") else "") + "; " \
        if proto else ""
    lines.append(
        f"{name}thresholds: inlier {th['inlier_m'] * 100:.1f} cm, FMR inlier ratio "
        f"{'>=' if th.get('fmr_at_least') else '>'} {th['fmr_inlier_ratio']}, repeatability "
        f"{th['repeatability_m'] * 100:.0f} cm, RR RMSE < "
        f"{th['registration_rmse_m'] * 100:.0f} cm (PnP-RANSAC "
        f"{th.get('pnp_solver', 'epnp').upper()}, {th['pnp_reprojection_px']} px, "
        f"{th['pnp_iterations']} iterations), localisation {th['localization_m'] * 100:.0f} "
        f"cm / {th['localization_deg']:.0f} deg; keypoints per side: {_budget(results)}")
    if "published" in results:
        from p2net.eval.published import format_published

        lines.append(format_published(results))
    warn = overlap_warning(results.get("training_overlap")) if results.get("checkpoint") else None
    if warn:
        lines.append(warn)
    if results.get("training_health"):
        lines.append(f"WARNING: the checkpoint's training ended stalled: "
                     f"{results['training_health']}")
    if results.get("missing_pairs"):
        lines.append(f"features file: no features for {len(results['missing_pairs'])} pairs "
                     f"(e.g. {results['missing_pairs'][0]})")
    return "\n".join(lines)


def summarize_localization(rows: list[dict], th: Thresholds) -> dict[str, dict]:
    """Per scene and over all: queries, median errors (cm, deg), recall within the
    thresholds' localisation distance and angle (5 cm, 5 deg)."""
    by: dict[str, list[dict]] = defaultdict(list)
    for r in rows:
        by[r["scene"]].append(r)
    by["all"] = list(rows)

    def one(rs):
        t = np.array([r["translation_error_m"] for r in rs], np.float64)
        a = np.array([r["rotation_error_deg"] for r in rs], np.float64)
        ok = (t < th.localization_m) & (a < th.localization_deg)
        return {"queries": len(rs), "median_translation_cm": float(np.median(t) * 100)
                if len(rs) else float("inf"),
                "median_rotation_deg": float(np.median(a)) if len(rs) else float("inf"),
                "recall": float(ok.mean()) if len(rs) else 0.0}

    return {sc: one(rs) for sc, rs in sorted(by.items(), key=lambda x: x[0] == "all")}


def format_localization_table(results: dict) -> str:
    th = results["thresholds"]
    width = max([12] + [len(m) for m in results["summary"]])
    head = (f"{'method':<{width}} {'scene':<12} {'queries':>7} {'median cm':>10} "
            f"{'median deg':>10} {'recall':>7}")
    lines = [head, "-" * len(head)]
    for name, scenes in results["summary"].items():
        for sc, v in scenes.items():
            lines.append(f"{name:<{width}} {sc:<12} {v['queries']:>7} "
                         f"{v['median_translation_cm']:>10.2f} {v['median_rotation_deg']:>10.2f}"
                         f" {v['recall']:>7.3f}")
    per = f"{results['map_fragments']} by " if results.get("retrieval", ORACLE) == ORACLE \
        else ""
    lines.append(f"map: {results['map_size']} fragments; candidates per query: "
                 f"{per}{results['candidates']}; recall: within "
                 f"{th['localization_m'] * 100:.0f} cm and {th['localization_deg']:.0f} deg; "
                 f"PnP-RANSAC {th['pnp_reprojection_px']} px, {th['pnp_iterations']} iterations")
    if results.get("retrieval", ORACLE) == ORACLE:
        lines.append("retrieval: ORACLE (the ground-truth pose chose each query's map "
                     "fragments): an upper bound of retrieval, not a localisation result")
    warn = overlap_warning(results.get("training_overlap")) if results.get("checkpoint") else None
    if warn:
        lines.append(warn.replace("evaluated pairs", "query images"))
    return "\n".join(lines)
