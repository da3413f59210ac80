"""The bench's readers of committed results: results_table's seed means and margins, and
health_logs' side-by-side logs and the step where two runs part (on small made-up results
whose answers are known)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parent.parent / "bench"


def view(ir: float, krep: float, rr: float) -> dict:
    return {"inlier_ratio": ir, "feature_matching_recall": 0.0, "keypoint_repeatability": krep,
            "registration_recall": rr, "pairs": 10}


def result(path: Path, name: str, trained: tuple, random: tuple, log: list | None = None):
    point = {"step": 100, "train_wall_s": 60.0,
             "views": {"b": {"trained": view(*trained),
                             "trained (random keypoints)": view(*random),
                             "untrained": view(0, 0, 0)}}}
    rec = {"name": name, "commit": "0123456789",
           "results": [{"variant": "cpu", "seed": 0, "points": [point], "log": log or []}]}
    (path / f"{name}.json").write_text(json.dumps(rec))


def run(script: str, *args: str) -> str:
    r = subprocess.run([sys.executable, str(BENCH / script), *args], capture_output=True,
                       text=True, check=True)
    return r.stdout


def test_results_table_means_seeds_and_margins(tmp_path):
    result(tmp_path, "s0", (0.5, 0.30, 0.6), (0.4, 0.20, 0.5))
    result(tmp_path, "s1", (0.3, 0.10, 0.2), (0.4, 0.20, 0.5))
    out = run("results_table.py", "s0", "s1", "--results", str(tmp_path), "--mean",
              "--metrics", "ir,krep,rr")
    mean = next(line for line in out.splitlines() if line.startswith("| mean of 2"))
    assert "| 0.400 | 0.200 | 0.400 | 0.400 | 0.200 | 0.500 |" in mean
    margin = next(line for line in out.splitlines() if "trained - random kp" in line)
    assert "| +0.000 | +0.000 | -0.100 |" in margin
    # without --mean: the rows alone, the control column empty for results without it
    plain = run("results_table.py", "s0", "--results", str(tmp_path))
    assert "mean of" not in plain and "| - | - |" in plain


def log_rows(acc: list[float]) -> list[dict]:
    return [{"step": 100 * (k + 1), "accuracy": a, "d_pos": 0.9, "d_neg": 0.8, "lr": 1e-3,
             "margin": -0.1, "grad_norm": 1.0 + a} for k, a in enumerate(acc)]


def test_health_logs_finds_where_two_runs_part(tmp_path):
    # equal for three windows, apart by more than 0.02 from step 400 on (a brief gap at
    # 200 that closes again does not count)
    result(tmp_path, "a", (0, 0, 0), (0, 0, 0), log_rows([0.1, 0.2, 0.3, 0.40, 0.45, 0.5]))
    result(tmp_path, "b", (0, 0, 0), (0, 0, 0), log_rows([0.1, 0.25, 0.3, 0.43, 0.55, 0.7]))
    out = run("health_logs.py", str(tmp_path / "a.json"), str(tmp_path / "b.json"),
              "--every", "200")
    assert "**accuracy**" in out and "| 600 | 0.5 | 0.7 |" in out
    assert "from step 400 their training accuracy stays more than 0.02 apart" in out
    assert "(0.400 vs 0.430; at the end 0.500 vs 0.700)" in out


def test_health_logs_refuses_results_without_logs(tmp_path):
    result(tmp_path, "old", (0, 0, 0), (0, 0, 0))
    with pytest.raises(subprocess.CalledProcessError) as e:
        run("health_logs.py", str(tmp_path / "old.json"))
    assert "health log" in e.value.stderr


def test_step_seconds_survive_resumes_and_pauses(monkeypatch):
    """A curve's training time is the sum of its steps' own seconds (the same however often
    the run resumed), with a step the queue held stopped counted at the median step; and a
    rescored checkpoint's eval folder names its run."""
    monkeypatch.syspath_prepend(str(BENCH))
    import learn_bench

    rows = [{"step": i, "step_s": 0.3, "data_s": 0.1} for i in range(1, 100)]
    assert learn_bench.step_seconds(rows) == pytest.approx(99 * 0.4)
    rows.append({"step": 100, "step_s": 900.0, "data_s": 0.1})  # SIGSTOP for 15 minutes
    assert learn_bench.step_seconds(rows) == pytest.approx(100 * 0.4)
    resumed = {"step": 100, "train_wall_s": 12.0, "train_step_s": 40.0}
    assert learn_bench.train_seconds(resumed) == 40.0
    assert learn_bench.train_seconds({"step": 100, "train_wall_s": 12.0}) == 12.0
    # two runs' checkpoints under one WORK are scored into different eval folders
    a, b = Path("/w/shared/run-cpu/step-5000.pt"), Path("/w/shared/run-cpu-x8/step-5000.pt")
    assert learn_bench.run_name(a) != learn_bench.run_name(b)


def test_curve_plot_reads_training_and_rescoring_jobs(tmp_path):
    """curve_plot tables a training job's curve (a list of variants) and an --evaluate job's
    (one run of rescored checkpoints) side by side, each labelled by its job, with the
    detector's margin over random keypoints; and draws them."""
    def pt(step, trained, random):
        return {"step": step, "views": {"b": {"trained": view(*trained),
                                              "trained (random keypoints)": view(*random)}}}
    train_job = {"name": "curve", "commit": "0", "results": [
        {"variant": "cpu-x8", "seed": 0, "log": [],
         "points": [pt(100, (0.5, 0.2, 0.6), (0.4, 0.3, 0.6)),
                    pt(200, (0.6, 0.3, 0.7), (0.5, 0.3, 0.6))]}]}
    eval_job = {"name": "curve-spread", "commit": "0", "results": {
        "checkpoints": [], "points": [pt(100, (0.55, 0.35, 0.8), (0.4, 0.3, 0.6))]}}
    (tmp_path / "a.json").write_text(json.dumps(train_job))
    (tmp_path / "b.json").write_text(json.dumps(eval_job))
    pytest.importorskip("matplotlib")
    out = run("curve_plot.py", str(tmp_path / "a.json"), str(tmp_path / "b.json"),
              "--png", str(tmp_path / "c.png"))
    assert "| curve (cpu-x8 s0) | 200 | (b) far TUM | 0.600 / 0.500 (+0.100) |" in out
    assert "| curve-spread | 100 | (b) far TUM | 0.550 / 0.400 (+0.150) | 0.350 / 0.300 " \
           "(+0.050) | 0.800 / 0.600 (+0.200) |" in out
    assert (tmp_path / "c.png").stat().st_size > 1000
    # two rescoring jobs of one run's checkpoints under the same thresholds are one series
    def ck(step, trained):
        return {**pt(step, trained, (0.4, 0.3, 0.6)), "checkpoint": f"/w/run-a/step-{step}.pt"}
    for name, step, other in (("a-spread-20k", 100, "d"), ("a-spread-40k", 400, "e")):
        (tmp_path / f"{other}.json").write_text(json.dumps({"name": name, "results": {
            "thresholds": {"nms_3d_m": 0.0375}, "points": [ck(step, (0.5, 0.2, 0.6))]}}))
    out = run("curve_plot.py", str(tmp_path / "e.json"), str(tmp_path / "d.json"))
    rows = [line for line in out.splitlines() if line.startswith("| a-spread |")]
    assert [line.split(" | ")[1] for line in rows] == ["100", "400"], out
