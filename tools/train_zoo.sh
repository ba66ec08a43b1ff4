#!/usr/bin/env bash
# The exact commands that made the bundled models (mocha_mvs/weights/*.safetensors), from the repo root.
# Data: `mocha synth` is deterministic per (seed, scan), so these reproduce the training scans.
# Held out: `mocha demo` renders its scan with seed 9001 (other rig noise, other scenes), never trained on.
# Choices, curves and the wall/CPU time each run got on 2 cores: docs/TRAINING.md.
#
#   tools/train_zoo.sh mvs       data + training (or its resume) + export of mvs-tiny-synth
#   tools/train_zoo.sh stereo    the same for stereo-tiny-synth
#
# A stopped training resumes from its newest checkpoint: run the same line again (it passes --resume
# once out_dir holds a checkpoint). Run nothing else heavy on the machine meanwhile. The export (`mocha export`)
# refuses a checkout with uncommitted changes: commit the recipe before training, so that the commit the
# weights record is the code that made them (the bundled files predate this; docs/TRAINING.md).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/zoo mocha_mvs/weights

train() {  # train CONFIG OUT_DIR [overrides...]: a fresh run, or the resume of a stopped one
  local config=$1 out=$2
  shift 2
  if ls "$out"/checkpoints/step_* > /dev/null 2>&1; then
    mocha train --config "$config" "out_dir=$out" "$@" --resume
  else
    mocha train --config "$config" "out_dir=$out" "$@"
  fi
}

mvs() {
  # 100 scans of the DTU-like rig at 640x512 (DTU's training size), 12 views, lights 0 3 5, training
  # layout only (~10 s a scan, 3.4 GB). Scans 1-98 train, 99-100 validate (configs/zoo/mvs_tiny_synth.yaml).
  local data="mocha synth runs/zoo/synth_mvs --scans 100 --size 640x512 --views 12 --seed 101 --train-only --lights 0 3 5 --workers 2"
  [ -f runs/zoo/synth_mvs/Depths_raw/scan100/depth_map_0011.pfm ] || $data
  # 1800 steps of batch 2 on 256x320 crops (H x W), seed 9, BatchNorm trained (from scratch: freeze_bn auto).
  train configs/zoo/mvs_tiny_synth.yaml runs/zoo/mvs_tiny_synth >> runs/zoo/train_mvs.log 2>&1
  # Export: the checkpoint with the best validation mean |depth error| (full 640x512 images of scans 99-100),
  # with its training config and the data command embedded; refused if the checkout has uncommitted changes.
  mocha export runs/zoo/mvs_tiny_synth/checkpoints/best mocha_mvs/weights/mvs-tiny-synth.safetensors --data-command "$data"
}

stereo() {
  # 100 scans of the DTU-like rig at 640x512, 8 views, each view with a stereo partner 4-100 mm to its
  # right (log-uniform per pair: disparities ~5-230 px), light 3, training layouts only (~8 s a scan).
  # Scans 1-98 train, 99-100 validate (configs/zoo/stereo_tiny_synth.yaml).
  local data="mocha synth runs/zoo/synth_stereo --scans 100 --size 640x512 --views 8 --seed 202 --stereo --train-only --lights 3 --baseline-range 4 100 --workers 2"
  [ -f runs/zoo/synth_stereo/stereo/scan100/00000007/disp0GT.pfm ] || $data
  # 1500 steps of batch 2 on 256x320 crops scaled 0.5-1.23x, seed 9, BatchNorm trained (freeze_bn auto).
  train configs/zoo/stereo_tiny_synth.yaml runs/zoo/stereo_tiny_synth >> runs/zoo/train_stereo.log 2>&1
  # Export: the checkpoint with the best validation EPE (16 full 640x512 pairs of scans 99-100), as for mvs.
  mocha export runs/zoo/stereo_tiny_synth/checkpoints/best mocha_mvs/weights/stereo-tiny-synth.safetensors --data-command "$data"
}

case "${1:-}" in
  mvs) mvs ;;
  stereo) stereo ;;
  *) echo "usage: tools/train_zoo.sh mvs|stereo" >&2; exit 2 ;;
esac
