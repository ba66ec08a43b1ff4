#!/usr/bin/env bash
# What the GPU machine needs and cannot make or fetch, prepared here under .device_carry/ (ignored by
# git). That machine has Python 3.12, torch, numpy 2, OpenCV, PyYAML, safetensors, tqdm, SciPy, numba
# and scikit-image, but no plyfile, open3d, trimesh or pycolmap, and reaches no package registry; the
# device tool's `carry` takes one of these folders along with the repository (~15 MB), under the
# 64 MiB a call may send. Data travels, not packages (but for the check's one wheel): what runs there
# (the trainer, the data readers, tools/pack_scans.py, tools/summarise_training.py,
# bench/device_check.py) imports none of the four missing ones (plyfile only inside
# mocha_mvs.io.ply.read_ply, which none of them calls; tests/test_gpu_machine_imports.py), so a folder
# holds what that machine cannot make or reach:
#
#   tools/prepare_device_carry.sh [check]  .device_carry/check (29 MiB): what bench/device_check.py reads
#                                          (the V1.1 and IGEV-MVS fixtures, DTU scan 24's cameras and 3
#                                          quarter images, the cones pair, tiny mocha-synth scans) and a
#                                          plyfile wheel (pure Python, 36 kB), which the check's documented
#                                          command installs and its report names
#   tools/prepare_device_carry.sh zoo      .device_carry/zoo (37 MiB): the scans tools/train_zoo_gpu.sh
#                                          trains on, rendered here with `mocha synth` (it needs open3d)
#   tools/prepare_device_carry.sh zoo-smoke  .device_carry/zoo-smoke (< 1 MiB): the same at toy size
#                                          (64x32, 2 scans a head) for `tools/train_zoo_gpu.sh --cpu-smoke`
#
# Run from a checkout with the project's dependencies (pip install -e .), ../shared beside it and network
# access for the one wheel (check only). DEVICE_CARRY=DIR writes DIR/{check,zoo,zoo-smoke} instead. The
# zoo scans: the seeds of tools/train_zoo.sh at 320x256, the size of the CPU recipe's crops, so that 4x
# as many views fit (ZOO_* below; the script refuses a folder that would not fit). The commands that
# use the folders: docs/BENCHMARKS.md ("Device check") and tools/train_zoo_gpu.sh.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
OUT=${DEVICE_CARRY:-.device_carry}
PLYFILE=1.1.5  # the version installed here; pure Python, needs numpy >= 2 (the GPU machine has 2.5)
LIMIT_MIB=60   # a folder and the tracked files together, below the tool's 64 MiB

# Size and scan counts of the zoo data (tools/train_zoo.sh renders 100 scans at 640x512).
ZOO_SIZE=${ZOO_SIZE:-320x256}
ZOO_MVS_SCANS=${ZOO_MVS_SCANS:-7}
ZOO_MVS_VIEWS=${ZOO_MVS_VIEWS:-6}
ZOO_STEREO_SCANS=${ZOO_STEREO_SCANS:-9}
ZOO_STEREO_VIEWS=${ZOO_STEREO_VIEWS:-7}

fits() {  # fits DIR: fail unless DIR and the tracked files together stay under LIMIT_MIB
  local dir_kib repo_kib
  dir_kib=$(du -sk "$1" | cut -f1)
  repo_kib=$(git ls-files -z | xargs -0 -r du -ck | tail -n 1 | cut -f1)
  repo_kib=${repo_kib:-0}
  echo "$1: $((dir_kib / 1024)) MiB; with the tracked files $(((dir_kib + repo_kib) / 1024)) MiB"
  if [ $((dir_kib + repo_kib)) -gt $((LIMIT_MIB * 1024)) ]; then
    echo "prepare_device_carry: $1 and the checkout exceed $LIMIT_MIB MiB; shrink it (ZOO_* for zoo)" >&2
    exit 1
  fi
}

check() {
  rm -rf "$OUT/check"
  python3 bench/device_check.py --prepare-carry "$OUT/check"
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
    --platform manylinux2014_x86_64 -d "$OUT/check" "plyfile==$PLYFILE"
  fits "$OUT/check"
}

zoo() {  # zoo NAME: render, pack and check $OUT/NAME/scans.tar.xz at the ZOO_* size
  local name=$1 tmp="$OUT/$1.render"
  rm -rf "$tmp" "${OUT:?}/$name"
  # tools/train_zoo.sh's seeds and lights; the stereo baselines doubled (8-200 mm), so that the
  # disparities at 320 px are those of the CPU recipe at 640 px (~5-230 px).
  python3 -m mocha_mvs synth "$tmp/synth_mvs" --scans "$ZOO_MVS_SCANS" --size "$ZOO_SIZE" \
    --views "$ZOO_MVS_VIEWS" --seed 101 --train-only --lights 0 3 5
  python3 -m mocha_mvs synth "$tmp/synth_stereo" --scans "$ZOO_STEREO_SCANS" --size "$ZOO_SIZE" \
    --views "$ZOO_STEREO_VIEWS" --seed 202 --stereo --train-only --lights 3 --baseline-range 8 200
  mkdir -p "$OUT/$name"
  python3 tools/pack_scans.py "$tmp" "$OUT/$name/scans.tar.xz"
  rm -rf "$tmp"
  fits "$OUT/$name"
}

case "${1:-check}" in
  check) check ;;
  zoo) zoo zoo ;;
  # Toy scans for the smoke run: its crops and batch (tools/train_zoo_gpu.sh) are sized for 64x32 frames.
  zoo-smoke)
    ZOO_SIZE=64x32 ZOO_MVS_SCANS=2 ZOO_MVS_VIEWS=3 ZOO_STEREO_SCANS=2 ZOO_STEREO_VIEWS=2
    zoo zoo-smoke ;;
  *) echo "usage: tools/prepare_device_carry.sh [check|zoo|zoo-smoke]" >&2; exit 2 ;;
esac
