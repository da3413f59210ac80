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
#   DATA/tum/rgbd_dataset_freiburg1_rpy/   TUM RGB-D freiburg1_rpy, the whole sequence (723
#       colour, 722 depth frames, rgb.txt, depth.txt, groundtruth.txt as the benchmark ships
#       them; CC BY 4.0): the same desk as freiburg1_xyz, turned about its three axes, from
#       the public repository jmstark/gpu_odometry, data/
#   DATA/sun3d/sun3d-sample/               100 frames of a SUN3D scene in 3DMatch's
#       7-Scenes-style files (frame-NNNNNN.color.png / .depth.png in mm / .pose.txt camera to
#       world, depth registered to colour, fx = fy = 570.342, (320, 240)): two sequences,
#       fragment-1 (frames 935-984) and fragment-2 (3160-3209), from andyzeng/3dmatch-toolbox
#       at commit 4b4a368, data/sample/depth-fusion-demo/, described by a scene.toml
#       (--dataset folder)
#
# Each repository is cloned shallow, with only the folder needed (git sparse checkout).
# MIRROR_TUM / MIRROR_3DMATCH / MIRROR_RPY may name local clones (or bare git directories)
# to read instead of cloning. Re-running skips what is already laid out.
set -euo pipefail

DATA=${1:?usage: bash bench/get_real_data.sh DATA}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
mkdir -p "$DATA"
DATA=$(cd "$DATA" && pwd)
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT

# fetch_dir REPO MIRROR SUBDIR DEST [COMMIT]: SUBDIR of the repository at COMMIT (default
# HEAD) into DEST.
fetch_dir() {
  local repo=$1 mirror=$2 sub=$3 dest=$4 rev=${5:-HEAD} src
  if [ -n "$mirror" ]; then
    src=$mirror
  elif [ "$rev" = HEAD ]; then
    src=$TMP/$(basename "$repo")
    git clone -q --depth 1 --filter=blob:none --sparse "https://github.com/$repo.git" "$src"
    git -C "$src" sparse-checkout set "$sub"
  else
    src=$TMP/$(basename "$repo")-$rev
    git clone -q --filter=blob:none --no-checkout "https://github.com/$repo.git" "$src"
  fi
  mkdir -p "$dest"
  # git archive reads work trees and bare directories alike.
  git --git-dir="$( [ -d "$src/.git" ] && echo "$src/.git" || echo "$src")" archive "$rev" \
    "$sub" 2>/dev/null | tar -x -C "$TMP" 2>/dev/null || true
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
rpy=$DATA/tum/rgbd_dataset_freiburg1_rpy
if [ "$(ls "$rpy/rgb" 2>/dev/null | wc -l)" != 723 ]; then
  echo "TUM RGB-D freiburg1_rpy -> $rpy"
  fetch_dir jmstark/gpu_odometry "${MIRROR_RPY:-}" data "$TMP/rpy"
  mkdir -p "$rpy"
  cp -r "$TMP/rpy/rgb" "$TMP/rpy/depth" "$TMP/rpy/rgb.txt" "$TMP/rpy/depth.txt" \
    "$TMP/rpy/groundtruth.txt" "$rpy/"
fi
[ "$(ls "$rpy/rgb" | wc -l)" = 723 ] && [ "$(ls "$rpy/depth" | wc -l)" = 722 ] || {
  echo "error: $rpy does not hold 723 rgb and 722 depth frames" >&2; exit 1; }

sun=$DATA/sun3d/sun3d-sample
if [ "$(find "$sun" -name "frame-*" 2>/dev/null | wc -l)" != 300 ]; then
  echo "SUN3D sample (3dmatch-toolbox 4b4a368) -> $sun"
  fetch_dir andyzeng/3dmatch-toolbox "${MIRROR_3DMATCH:-}" data/sample/depth-fusion-demo \
    "$TMP/sun" 4b4a368
  mkdir -p "$sun"
  for k in 1 2; do
    rm -rf "$sun/fragment-$k"
    cp -r "$TMP/sun/fragment-$k-rgbd-frames" "$sun/fragment-$k"
  done
  cp "$HERE/data_manifests/sun3d-sample.toml" "$sun/scene.toml"
fi
[ "$(find "$sun" -name "frame-*.png" | wc -l)" = 200 ] || {
  echo "error: $sun does not hold 100 frames (200 images)" >&2; exit 1; }

echo "laid out under $DATA: tum/rgbd_dataset_freiburg1_xyz (798 frames), 7scenes/redkitchen" \
  "(50 frames), 7scenes/stairs (9 frames), tum/rgbd_dataset_freiburg1_rpy (723 frames)," \
  "sun3d/sun3d-sample (100 frames)"
