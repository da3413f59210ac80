#!/usr/bin/env bash
# One script, two verbs (the README's quick start):
#   bash scripts/dev.sh demo   synth -> check-dataset -> build-pairs -> inspect -> train -> eval
#   bash scripts/dev.sh test   lint and run the test suite (test -m "not slow": the fast tier)
# Both first bootstrap, idempotently: a venv in .venv, torch==2.13.0 when no torch is
# installed (a CPU wheel; a bare "torch" would pull a multi-GB CUDA build), this package
# with its test extra, and Debian's libusb-1.0-0 when open3d cannot import without it.
set -euo pipefail

ROOT=$(cd "$(dirname "$(readlink -f "${BASH_SOURCE[0]}")")/.." && pwd)
VENV=${P2DATA_VENV:-$ROOT/.venv}
PYTHON=${PYTHON:-python3}
PY="$VENV/bin/python"
cd "$ROOT"

say() { printf '[dev.sh] %s\n' "$*" >&2; }

ensure_open3d_imports() {
  local err
  if err=$("$PY" -c "import open3d" 2>&1); then return 0; fi
  if grep -q "libusb" <<<"$err"; then
    if [ "$(id -u)" = 0 ]; then
      say "open3d needs Debian's libusb-1.0-0; installing it"
      apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0
      "$PY" -c "import open3d" && return 0
    else
      say "open3d cannot import: it needs Debian's libusb-1.0-0. Run, as root:"
      say "  apt-get update && apt-get install -y libusb-1.0-0"
      exit 1
    fi
  fi
  say "open3d cannot import:"; printf '%s\n' "$err" >&2; exit 1
}

bootstrap() {
  if [ ! -x "$PY" ]; then
    say "creating virtual environment $VENV"
    "$PYTHON" -m venv "$VENV" || {
      say "could not create a venv; on Debian run: apt-get install -y python3-venv"; exit 1; }
  fi
  if ! "$PY" -c "import torch" 2>/dev/null; then
    say "installing torch==2.13.0 (CPU wheel) first"
    "$PY" -m pip install -q torch==2.13.0
  fi
  local stamp="$VENV/.p2data-installed" want
  want=$(sha256sum pyproject.toml | cut -c1-16)
  if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ] || ! "$PY" -c "import p2data, p2data_cli, p2data_manifests, torch, pytest" 2>/dev/null; then
    say "installing p2data (editable) with its test extra"
    "$PY" -m pip install -q -e ".[test]"
    echo "$want" >"$stamp"
  fi
  ensure_open3d_imports
}

demo() {
  local out="${P2_DEMO_OUT:-$ROOT/out/demo}" bin="$VENV/bin"
  # Clutter and wall relief give the geometry-only point branch local detail to learn from.
  # Five trajectories through one room: seq-01..04 train (TrainSplit), seq-05 is held out.
  # More trajectories, not more steps, are what lifted held-out matching (docs/benchmarks-history.md,
  # "The demo's comparison on validation sequences").
  "$bin/p2data" synth --out "$out/7scenes" --scene synth --num-sequences 5 \
    --frames-per-sequence "${P2_DEMO_FRAMES:-60}" --seed 0 --num-clutter 150 --overwrite
  "$bin/p2data" check-dataset --root "$out/7scenes" --scene synth
  # The cpu preset: 2.5 cm fragments, what `p2net-train --preset cpu` trains on as it is
  # (the p2net preset's 1.5 cm would triple the point branch's work).
  "$bin/p2data" build-pairs --root "$out/7scenes" --scene synth --split all \
    --out "$out/pairs" --workers 2 --preset cpu
  "$bin/p2data" inspect "$out/pairs/synth/seq-01.h5" --verify --render 0 \
    --png "$out/seq-01-pair0.png"
  # A short run of the cpu recipe on the train sequences (seq-01..04), at quarter-resolution
  # images and the shards' 2.5 cm pyramid: a step takes a third of the time and each pixel
  # and point sees more of the room, so the network learns within the demo's minutes
  # (docs/benchmarks-history.md, "The demo") ...
  "$bin/p2net-train" --preset cpu --shards "$out/pairs/synth/seq-0[1-4].h5" --out "$out/run" \
    --steps "${P2_DEMO_STEPS:-300}" --overwrite
  # ... evaluated on the held-out test sequence (seq-05, all 60 pairs: 10 pairs left the
  # comparison to noise), beside the untrained network.
  "$bin/p2net-eval" --shards "$out/pairs/synth/seq-05.h5" --checkpoint "$out/run/last.pt" \
    --keypoints 1000 ${P2_DEMO_EVAL_PAIRS:+--max-pairs "$P2_DEMO_EVAL_PAIRS"} \
    --compare-untrained --results "$out/eval.json"
  echo
  echo "demo outputs:"
  echo "  synthetic 7-Scenes-layout scene:  $out/7scenes/synth (mesh.ply, synth.json, seq-01..05)"
  echo "  shards and manifest:              $out/pairs/synth/*.h5, $out/pairs/manifest.json"
  echo "  rendered pair:                    $out/seq-01-pair0.png"
  echo "  training run:                     $out/run (last.pt, metrics.jsonl, config.json)"
  echo "  evaluation:                       $out/eval.json"
}

run_tests() {
  "$VENV/bin/ruff" check p2data p2net cli tests bench
  # One test process more than cores, at most 8 (P2_TEST_WORKERS; 0: one, in this process),
  # each on one math thread (tests/conftest.py): on 2 cores a third process fills the time
  # the others wait (files, starting commands; docs/benchmarks.md, "The test suite"). The
  # scenes and shards many tests read are made once per run.
  local cores workers
  cores="$(nproc 2>/dev/null || echo 2)"
  workers="${P2_TEST_WORKERS:-$(( cores + 1 < 8 ? cores + 1 : 8 ))}"
  # The geometry kernels compiled once before the test processes start: a fresh clone has
  # no numba cache yet, and every process that builds before it is written compiles them
  # itself (10 s each here).
  "$PY" -c "from p2data.geometry import kernels; kernels.ensure_compiled()"
  if [ "$workers" = 0 ]; then
    "$PY" -m pytest -q "$@"
  else
    "$PY" -m pytest -q -n "$workers" --dist loadgroup "$@"
  fi
}

case "${1:-}" in
  demo) bootstrap; demo ;;
  test) shift; bootstrap; run_tests "$@" ;;
  *) echo "usage: bash scripts/dev.sh demo|test [pytest args]" >&2; exit 2 ;;
esac
