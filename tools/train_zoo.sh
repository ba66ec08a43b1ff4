#!/usr/bin/env bash
# The exact commands that made the bundled models (mocha_mvs/weights/*.safetensors), from the repo root.
# Data: `mocha synth` is deterministic per (seed, scan), so these reproduce the training scans.
# Held out: `mocha demo` renders its scan with seed 9001 (other rig noise, other scenes), never trained on.
# Choices, curves and the wall/CPU time each run got on 2 cores: docs/TRAINING.md.
#
#   tools/train_zoo.sh mvs       data + training (or its resume) + export of mvs-tiny-synth
#   tools/train_zoo.sh stereo    the commands that made the bundled stereo-tiny-synth (see the note there)
#
# A stopped training resumes from its newest checkpoint: run the same line again (it passes --resume
# once out_dir holds a checkpoint). Run nothing else heavy on the machine meanwhile.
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
  [ -f runs/zoo/synth_mvs/Depths_raw/scan100/depth_map_0011.pfm ] ||
    mocha synth runs/zoo/synth_mvs --scans 100 --size 640x512 --views 12 --seed 101 --train-only --lights 0 3 5 \
      --workers 2
  # 1800 steps of batch 2 on 256x320 crops (H x W), seed 9, BatchNorm trained (from scratch: freeze_bn auto).
  train configs/zoo/mvs_tiny_synth.yaml runs/zoo/mvs_tiny_synth >> runs/zoo/train_mvs.log 2>&1
  # Export: the checkpoint with the best validation mean |depth error| (full 640x512 images of scans 99-100).
  cp runs/zoo/mvs_tiny_synth/checkpoints/best/model.safetensors mocha_mvs/weights/mvs-tiny-synth.safetensors
}

stereo() {
  # NOTE: the bundled stereo-tiny-synth was made by these commands at commit d81dc70, i.e. with the
  # synthetic generator before photo textures and per-scan lighting (80c5c33); the same command renders
  # other images now. Retraining it on the new generator is the open part of issue 13 (docs/TRAINING.md).
  mocha synth runs/zoo/synth_stereo --scans 3 --size 320x256 --views 8 --seed 202 --stereo --workers 1
  # Phase 1: 120 steps on 96x160 crops (configs/zoo/stereo_tiny_synth.yaml: scans 1-2 train, 3 val).
  mocha train --config configs/zoo/stereo_tiny_synth.yaml freeze_bn=bn2d > runs/zoo/train_stereo.log 2>&1
  # Phase 2: from phase 1, smaller crops and down-scaling to 0.43x; seed 10.
  mocha train --config configs/zoo/stereo_tiny_synth.yaml freeze_bn=bn2d \
    init_checkpoint=runs/zoo/stereo_tiny_synth/checkpoints/step_00000120/model.safetensors \
    steps=240 optim.lr=0.0005 seed=10 val_every=80 'data.augment.crop=[64,128]' data.augment.min_scale=-1.2 \
    data.augment.max_scale=0.3 'data.augment.eraser_size=[8,24]' out_dir=runs/zoo/stereo_tiny_synth_ft \
    > runs/zoo/train_stereo_ft.log 2>&1
  # Export: phase 2's best validation EPE (step 160 of 240).
  cp runs/zoo/stereo_tiny_synth_ft/checkpoints/best/model.safetensors mocha_mvs/weights/stereo-tiny-synth.safetensors
}

case "${1:-}" in
  mvs) mvs ;;
  stereo) stereo ;;
  *) echo "usage: tools/train_zoo.sh mvs|stereo" >&2; exit 2 ;;
esac
