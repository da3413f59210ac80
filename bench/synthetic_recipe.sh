# voxel-size: 0.025
# The synthetic-only recipe of P2-Net: varied synthetic rooms (p2data synth --variety: every
# room its own shape, furniture, textures, lights and Kinect-v1-like sensor with its own
# cameras), built with the cpu preset (2.5 cm fragments), and the cpu network trained on them
# alone (`--preset transfer`), validated on two other rooms. Reads no real frame. Measured on
# 2 idle CPU cores: 39.0 min in all (rooms 7.8, shards 0.9, 2200 training steps 30.3;
# docs/benchmarks-history.md, "Transfer").
#
#   bash bench/synthetic_recipe.sh OUT        -> OUT/run/best.pt (and last.pt)
#
# SCENES, FRAMES and STEPS override the sizes (the defaults are the measured recipe);
# PRESET the training recipe (default transfer); PHOTOS=1 makes half of the rooms' materials
# photographs (p2data synth --photo-textures; pip install 'p2data[photos]'); BIN the folder
# of the p2data / p2net-train commands (default: the repository's .venv/bin when it holds
# them, else the commands on PATH, as pip installs them).
set -euo pipefail

OUT=${1:?usage: bash bench/synthetic_recipe.sh OUT}
ROOT=$(cd "$(dirname "$(readlink -f "${BASH_SOURCE[0]}")")/.." && pwd)
if [ -z "${BIN:-}" ]; then
  if [ -x "$ROOT/.venv/bin/p2data" ]; then BIN=$ROOT/.venv/bin
  else BIN=$(dirname "$(command -v p2data || echo /nonexistent/p2data)"); fi
fi
for cmd in p2data p2net-train; do
  [ -x "$BIN/$cmd" ] || { echo "error: no $cmd command in $BIN nor on PATH: pip install" \
    "'p2data[train]' (or set BIN to the folder that holds it)" >&2; exit 2; }
done
SCENES=${SCENES:-40}
FRAMES=${FRAMES:-40}
STEPS=${STEPS:-2200}
PRESET=${PRESET:-transfer}
PHOTO_FLAG=()
[ "${PHOTOS:-0}" = 1 ] && PHOTO_FLAG=(--photo-textures)
mkdir -p "$OUT"
say() { printf '[synthetic_recipe %s] %s\n' "$(date +%H:%M:%S)" "$*" >&2; }

say "synthetic rooms: $SCENES for training, 2 for validation, $FRAMES frames each"
"$BIN/p2data" synth --out "$OUT/synth" --scene room --num-scenes "$SCENES" --variety \
  --layout folder --num-sequences 1 --frames-per-sequence "$FRAMES" --seed 1000 --workers 2 \
  "${PHOTO_FLAG[@]}" -q
"$BIN/p2data" synth --out "$OUT/synth-val" --scene val --num-scenes 2 --variety \
  --layout folder --num-sequences 1 --frames-per-sequence "$FRAMES" --seed 9000 --workers 2 \
  "${PHOTO_FLAG[@]}" -q

say "shards (the cpu preset: 2.5 cm fragments)"
train_scenes=$(cd "$OUT/synth" && ls -d room-* | paste -sd, -)
val_scenes=$(cd "$OUT/synth-val" && ls -d val-* | paste -sd, -)
"$BIN/p2data" build-pairs --dataset folder --root "$OUT/synth" --scene "$train_scenes" \
  --preset cpu --out "$OUT/pairs" --workers 2 -q
"$BIN/p2data" build-pairs --dataset folder --root "$OUT/synth-val" --scene "$val_scenes" \
  --preset cpu --out "$OUT/pairs-val" --workers 2 -q

say "training: the $PRESET preset, $STEPS steps (step-N.pt kept every $((STEPS / 4)))"
"$BIN/p2net-train" --preset "$PRESET" --shards "$OUT/pairs" --val-shards "$OUT/pairs-val" \
  --out "$OUT/run" --steps "$STEPS" --keep-every $((STEPS / 4)) --overwrite -q
say "done: $OUT/run/best.pt (lowest validation loss), $OUT/run/last.pt"
