"""A training run's folder and what it records: the training shards it was trained on
(content hashes, splits, frames: checked against the split guards), the rows of
metrics.jsonl, and what ``--resume`` continues from (refusing other shards, dropping the
rows written after the checkpoint)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from p2data import atomic, schema
from p2data.errors import InputError, MissingInput
from p2net.data import provenance
from p2net.train.checkpoints import load_checkpoint

log = logging.getLogger(__name__)


def trained_on(train_paths: list[Path], val_paths: list[Path], allow_test: bool,
               content_hashes: bool = True) -> dict:
    """The record of the training shards a checkpoint carries (content hashes, sources,
    splits, frames), after the split guards (:func:`p2net.provenance.check_splits`);
    ``content_hashes`` False (the other ranks of a distributed run) leaves them out."""
    t = time.perf_counter()
    train_rec = [provenance.shard_record(p, content_hash=False) for p in train_paths]
    val_rec = [provenance.shard_record(p, content_hash=False) for p in val_paths]
    provenance.check_splits(train_rec, val_rec, allow_test)
    if content_hashes:
        for r in train_rec:
            r["content_hash"] = schema.content_hash(r["path"])
    log.info("recorded %d training shards (content hashes) in %.1f s", len(train_rec),
             time.perf_counter() - t)
    return {"shards": train_rec, "validation_shards": [r["path"] for r in val_rec]}


def check_same_data(path: Path, ck: dict, record: dict) -> None:
    """Refuse to resume a run on other training shards than its checkpoint's."""
    before = ck.get("trained_on")
    if before is None or any(r["content_hash"] is None for r in record["shards"]):
        return  # a checkpoint from before the record, or a rank that does not hash
    old = [r["content_hash"] for r in before["shards"]]
    new = [r["content_hash"] for r in record["shards"]]
    if old != new:
        changed = [r["path"] for r in record["shards"] if r["content_hash"] not in old]
        raise InputError(
            f"{path}: was trained on {len(old)} other shards than the {len(new)} given now"
            f"{' (new or changed: ' + ', '.join(changed[:5]) + ')' if changed else ''}; "
            "resume with the same --shards, or train again with --overwrite")


def resume_checkpoint(out: Path) -> dict:
    """``out/last.pt``; a folder without one gets an error that says what it holds."""
    path = out / "last.pt"
    if path.exists():
        return load_checkpoint(path)
    have = [n for n in ("config.json", "init.pt", "best.pt") if (out / n).exists()]
    rows = 0
    if (out / "metrics.jsonl").exists():
        rows = sum(1 for line in (out / "metrics.jsonl").read_text().splitlines() if line)
        have.append(f"metrics.jsonl ({rows} rows)")
    if not have:
        raise MissingInput(f"{path}: no checkpoint there, and {out} holds no run: "
                           "train without --resume")
    raise MissingInput(
        f"{path}: no checkpoint there; {out} holds {', '.join(have)}: the run stopped before "
        "its first checkpoint (every --checkpoint-minutes / --checkpoint-every), so there is "
        "nothing to resume. Run the same command without --resume to start again")


def truncate_metrics(path: Path, rows: int) -> None:
    """Keep the first ``rows`` lines of metrics.jsonl (those written before the checkpoint
    being resumed), atomically."""
    if not path.exists():
        return
    lines = [line for line in path.read_text().splitlines() if line]
    if len(lines) < rows:
        raise InputError(f"{path}: holds {len(lines)} rows, its checkpoint counted {rows}; "
                         "the metrics were edited or lost: train again with --overwrite")
    if len(lines) > rows:
        log.info("%s: dropping %d rows written after the checkpoint", path, len(lines) - rows)
        atomic.write_text(path, "".join(line + "\n" for line in lines[:rows]))


def read_metrics(run_dir: Path) -> list[dict]:
    """The rows of RUN_DIR/metrics.jsonl."""
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text()
            .splitlines() if line.strip()]
