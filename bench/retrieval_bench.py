"""Reading an hloc pairs file of a whole 7-Scenes test split (17,000 queries x 10 retrieved
database images) against the image names of the shards, as `p2net-eval --localize
--retrieval PAIRS.txt` does: the dictionary look-up of p2net.retrieval beside the scan of
every name per line it replaced (timed on the first lines and extrapolated: the whole file
would take minutes).

    python bench/retrieval_bench.py [--scan-lines 200]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from p2data import features as ff
from p2net.eval import retrieval

SCENES = ("chess", "fire", "heads", "office", "pumpkin", "redkitchen", "stairs")


def names(scene_seq: list[tuple[str, str]], n: int) -> dict:
    return {(sc, f"{seq}/frame-{i:06d}.color.png"): (ff.image_key(sc, seq, i), seq, i)
            for sc, seq in scene_seq for i in range(n)}


def scan_resolve(name: str, names_: dict, scene: str | None) -> tuple[str, str, int]:
    """The replaced look-up: every name compared, for every line."""
    hits = [(sc, v) for (sc, n), v in names_.items()
            if (n == name or f"{sc}/{n}" == name) and (scene is None or sc == scene)]
    return hits[0][1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scan-lines", type=int, default=200)
    args = ap.parse_args()
    queries = names([(s, "seq-03") for s in SCENES], 17000 // len(SCENES))
    database = names([(s, "seq-01") for s in SCENES], 26000 // len(SCENES))
    rng = np.random.default_rng(0)
    lines = [f"{sc}/{n} seq-01/frame-{j:06d}.color.png" for (sc, n) in queries
             for j in rng.choice(26000 // len(SCENES), 10, replace=False)]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "pairs.txt"
        path.write_text("\n".join(lines) + "\n")
        t = time.perf_counter()
        ranked = retrieval.read_pairs(path, queries, database)
        fast = time.perf_counter() - t
    scene_of = {v[0]: sc for (sc, _), v in queries.items()}
    t = time.perf_counter()
    for line in lines[:args.scan_lines]:
        q, db = line.split()
        scan_resolve(db, database, scene_of[scan_resolve(q, queries, None)[0]])
    slow = (time.perf_counter() - t) / args.scan_lines * len(lines)
    print(f"| pairs file | lines | queries | dictionary s | scan per line s (extrapolated from "
          f"{args.scan_lines} lines) | ratio |\n|---|---|---|---|---|---|\n"
          f"| 7-Scenes test split x 10 | {len(lines)} | {len(ranked)} | {fast:.2f} | "
          f"{slow:.0f} | {slow / fast:.0f}x |")


if __name__ == "__main__":
    main()
