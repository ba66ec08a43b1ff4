#!/usr/bin/env bash
# The bundled models' recipe (tools/train_zoo.sh, configs/zoo/*.yaml) on one CUDA GPU in <= 8 minutes:
# the same configs with the overrides below, on the scans that `tools/prepare_device_carry.sh zoo`
# renders beforehand and the device tool carries (the GPU machine cannot render them: `mocha synth`
# needs open3d). From the repo root, with the project importable (no install needed):
#
#   tools/train_zoo_gpu.sh [OUT]             both heads on the GPU; OUT (default runs/zoo_gpu) gets
#                                            {mvs,stereo}-tiny-synth-gpu.safetensors (the best validation
#                                            checkpoint), metrics_{mvs,stereo}.jsonl, curves_{mvs,stereo}.png
#                                            and summary_{mvs,stereo}.md
#   tools/train_zoo_gpu.sh --cpu-smoke OUT   the same steps on the CPU: toy scans (prepare_device_carry.sh
#                                            zoo-smoke, rendered into OUT/carry), 2 training steps a head
#
# The scans come from DEVICE_CARRY/zoo (--cpu-smoke: DEVICE_CARRY/zoo-smoke), DEVICE_CARRY being
# .device_carry by default; --cpu-smoke without DEVICE_CARRY renders its own. CI
# (tests/test_train_zoo_gpu.py) renders them first, then runs --cpu-smoke with DEVICE_CARRY set and
# plyfile, open3d and trimesh made unimportable, as they are on the GPU machine.
#
# The scans are all that is carried, because everything after them runs on what that machine has
# (Python 3.12, torch, numpy, OpenCV, PyYAML, safetensors, tqdm): tools/pack_scans.py is the standard
# library's tarfile and lzma; `mocha train` and its data readers import none of plyfile, open3d,
# trimesh or pycolmap (TensorBoard is optional: without it, metrics.jsonl only); and
# tools/summarise_training.py draws its curves with OpenCV, not matplotlib.
#
# The device tool's call (docs/TRAINING.md, "The GPU recipe"): carry [".device_carry/zoo"], command
#   tools/train_zoo_gpu.sh runs/zoo_gpu && cp runs/zoo_gpu/*.safetensors runs/zoo_gpu/*.png runs/zoo_gpu/*.jsonl $OUT/
#
# Scaled for the GPU: batch 8 instead of 2 (lr 1e-3 instead of 8e-4), float16 autocast with the
# GradScaler (precision=mixed), 8 loader workers, 1500 steps a head; full 320x256 frames of 7 MVS
# scans (6 views x 3 lights) and 9 stereo scans (7 pairs), the last scan of each validating, instead
# of 256x320 crops of 100 scans at 640x512: what fits one call's 64 MiB. Not run on a GPU yet, so the
# step count is an estimate (~60-100 ms a step expected for these 1.4-1.8 M-parameter heads); each
# training is stopped after STEP_LIMIT_S seconds whatever it reached, and the best checkpoint so far
# is exported, so that the whole stays within the 8 minutes.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"

SMOKE=0
if [ "${1:-}" = "--cpu-smoke" ]; then
  SMOKE=1
  shift
  [ -n "${1:-}" ] || { echo "usage: tools/train_zoo_gpu.sh --cpu-smoke OUT" >&2; exit 2; }
fi
OUT=${1:-runs/zoo_gpu}
# Seconds a training may take (0: no limit, the smoke run's, whose pace is the CI machine's).
STEP_LIMIT_S=${STEP_LIMIT_S:-$([ "$SMOKE" = 1 ] && echo 0 || echo 200)}
for head in mvs stereo; do
  if [ -e "$OUT/$head" ]; then
    echo "train_zoo_gpu: $OUT/$head exists; remove it or choose another OUT (nothing was overwritten)" >&2
    exit 2
  fi
done
mkdir -p "$OUT"

if [ "$SMOKE" = 1 ]; then
  # The GPU run's data path on toy scans: rendered and packed as for the GPU machine, then unpacked.
  if [ -z "${DEVICE_CARRY:-}" ]; then
    DEVICE_CARRY="$OUT/carry" tools/prepare_device_carry.sh zoo-smoke
  fi
  ARCHIVE="${DEVICE_CARRY:-$OUT/carry}/zoo-smoke/scans.tar.xz"
  # 64x32 frames: crops that fit them, 2 steps of batch 2 (BatchNorm needs 2 values at the 1/32 level of
  # a 32x32 crop), validation and a checkpoint at step 2.
  RUN=(device=cpu precision=mixed steps=2 batch_size=2 data.num_workers=0 threads=1 val_every=2 ckpt_every=2
       data.val_max_items=1)
  MVS_RUN=("data.crop=[32,64]")
  STEREO_RUN=("data.augment.crop=[32,32]" "data.augment.eraser_size=[8,16]")
else
  ARCHIVE="${DEVICE_CARRY:-.device_carry}/zoo/scans.tar.xz"
  RUN=(device=cuda precision=mixed steps=1500 batch_size=8 optim.lr=0.001 data.num_workers=8 threads=0
       val_every=250 ckpt_every=250)
  MVS_RUN=()
  STEREO_RUN=()
fi
python3 tools/pack_scans.py --unpack "$ARCHIVE" "$OUT/data"

scans() {  # scans DIR PATTERN: the scan numbers of the folders DIR/PATTERN (scanN or scanN_train)
  find "$1" -mindepth 1 -maxdepth 1 -type d -name "$2" | sed 's/.*scan\([0-9]*\).*/\1/' | sort -n | tr '\n' ' '
}

train() {  # train HEAD NAME ROOT SCANS... -- OVERRIDES...: train, export the best checkpoint, draw the curves
  local head=$1 name=$2 root=$3
  shift 3
  local all=()
  while [ "$1" != "--" ]; do all+=("$1"); shift; done
  shift
  local train_list val
  val=${all[-1]}
  train_list=$(IFS=,; echo "${all[*]:0:${#all[@]}-1}")
  local status=0
  timeout "$STEP_LIMIT_S" python3 -m mocha_mvs train --config "configs/zoo/${name//-/_}.yaml" \
    "out_dir=$OUT/$head" "data.root=$root" "data.train_scans=[$train_list]" "data.val_scans=[$val]" \
    "${RUN[@]}" "$@" || status=$?
  if [ "$status" = 124 ]; then
    echo "train_zoo_gpu: $head stopped after $STEP_LIMIT_S s, before its last step; exporting its best checkpoint"
  elif [ "$status" != 0 ]; then
    exit "$status"
  fi
  local ckpt="$OUT/$head/checkpoints/best/model.safetensors"
  if [ ! -f "$ckpt" ]; then  # stopped before its first validation: the newest checkpoint
    ckpt=$(find "$OUT/$head/checkpoints" -mindepth 1 -maxdepth 1 -name 'step_*' 2>/dev/null | sort | tail -n 1)
    ckpt=${ckpt:+$ckpt/model.safetensors}
  fi
  [ -n "$ckpt" ] && [ -f "$ckpt" ] || { echo "train_zoo_gpu: $head wrote no checkpoint" >&2; exit 1; }
  cp "$ckpt" "$OUT/$name-gpu.safetensors"
  cp "$OUT/$head/metrics.jsonl" "$OUT/metrics_$head.jsonl"
  python3 tools/summarise_training.py "$OUT/$head" --png "$OUT/curves_$head.png" > "$OUT/summary_$head.md"
}

read -r -a mvs_scans <<< "$(scans "$OUT/data/synth_mvs/Rectified" 'scan*_train')"
read -r -a stereo_scans <<< "$(scans "$OUT/data/synth_stereo/stereo" 'scan*')"
start=$SECONDS
train mvs mvs-tiny-synth "$OUT/data/synth_mvs" "${mvs_scans[@]}" -- "${MVS_RUN[@]}"
train stereo stereo-tiny-synth "$OUT/data/synth_stereo" "${stereo_scans[@]}" -- "${STEREO_RUN[@]}"
echo "train_zoo_gpu: both heads in $((SECONDS - start)) s; weights and curves in $OUT"
