#!/usr/bin/env bash
# Download and lay out the real RGB-D frames the learning benchmarks use (never committed):
#
#   bash bench/get_real_data.sh DATA
#
# writes
#   DATA/tum/rgbd_dataset_freiburg1_xyz/   TUM RGB-D freiburg1_xyz, all 798 colour and 798
#       depth frames, rgb.txt, depth.txt, groundtruth.txt, as the benchmark ships them
#       (CC BY 4.0, Sturm et al., IROS 2012), from the public repository
#       MarcelBruckner-TUMProjects/3D-Scanning-Motion-Capture, Exercise_1/data/
#   DATA/7scenes/redkitchen/seq-01/        7-Scenes redkitchen seq-01 frames 8-57 (50
#       original frames: colour, depth, pose; MSR-LA non-commercial licence), from the
#       public repository andyzeng/3dmatch-toolbox, data/sample/depth-fusion-demo/, with
#       TrainSplit.txt = sequence1 and an empty TestSplit.txt
#   DATA/7scenes/stairs/                   the 9-frame real sample of tests/data/
#
# Each repository is cloned shallow, with only the folder needed (git sparse checkout).
# MIRROR_TUM / MIRROR_3DMATCH may name local clones (or bare git directories) to read
# instead of cloning. Re-running skips what is already laid out.
set -euo pipefail

DATA=${1:?usage: bash bench/get_real_data.sh DATA}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
mkdir -p "$DATA"
DATA=$(cd "$DATA" && pwd)
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

# fetch_dir REPO MIRROR SUBDIR DEST: SUBDIR of the repository's HEAD into DEST.
fetch_dir() {
  local repo=$1 mirror=$2 sub=$3 dest=$4 src
  if [ -n "$mirror" ]; then
    src=$mirror
  else
    src=$TMP/$(basename "$repo")
    git clone -q --depth 1 --filter=blob:none --sparse "https://github.com/$repo.git" "$src"
    git -C "$src" sparse-checkout set "$sub"
  fi
  mkdir -p "$dest"
  # git archive reads work trees and bare directories alike.
  git --git-dir="$( [ -d "$src/.git" ] && echo "$src/.git" || echo "$src")" archive HEAD "$sub" \
    2>/dev/null | tar -x -C "$TMP" 2>/dev/null || true
  cp -r "$TMP/$sub/." "$dest/"
}

tum=$DATA/tum/rgbd_dataset_freiburg1_xyz
if [ "$(ls "$tum/rgb" 2>/dev/null | wc -l)" != 798 ]; then
  echo "TUM RGB-D freiburg1_xyz -> $tum"
  fetch_dir MarcelBruckner-TUMProjects/3D-Scanning-Motion-Capture "${MIRROR_TUM:-}" \
    Exercise_1/data/rgbd_dataset_freiburg1_xyz "$tum"
fi
[ "$(ls "$tum/rgb" | wc -l)" = 798 ] && [ "$(ls "$tum/depth" | wc -l)" = 798 ] || {
  echo "error: $tum does not hold 798 rgb and 798 depth frames" >&2; exit 1; }

rk=$DATA/7scenes/redkitchen
if [ "$(ls "$rk/seq-01" 2>/dev/null | wc -l)" != 150 ]; then
  echo "7-Scenes redkitchen seq-01 frames 8-57 -> $rk"
  fetch_dir andyzeng/3dmatch-toolbox "${MIRROR_3DMATCH:-}" \
    data/sample/depth-fusion-demo/rgbd-frames "$rk/seq-01"
  printf 'sequence1\r\n' > "$rk/TrainSplit.txt"
  : > "$rk/TestSplit.txt"
fi
[ "$(ls "$rk/seq-01" | wc -l)" = 150 ] || {
  echo "error: $rk/seq-01 does not hold 50 frames (150 files)" >&2; exit 1; }

if [ ! -d "$DATA/7scenes/stairs" ]; then
  cp -r "$HERE/tests/data/real_7scenes/stairs" "$DATA/7scenes/"
fi
echo "laid out under $DATA: tum/rgbd_dataset_freiburg1_xyz (798 frames), 7scenes/redkitchen" \
  "(50 frames), 7scenes/stairs (9 frames)"
