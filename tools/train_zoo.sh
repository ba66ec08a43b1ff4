#!/usr/bin/env bash
# The exact commands that made the bundled models (mocha_mvs/weights/*.safetensors), from the repo root.
# Data: `mocha synth` is deterministic per (seed, scan), so these reproduce the training scans.
# Held out: `mocha demo` renders its scan with seed 9001 (other rig noise, other scenes), never trained on.
# Training log summary and the wall/CPU time each run got on the shared 2-core machine: docs/TRAINING.md.
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/zoo mocha_mvs/weights
mocha synth runs/zoo/synth_mvs --scans 6 --size 160x128 --views 16 --seed 101 --workers 1
mocha synth runs/zoo/synth_stereo --scans 3 --size 320x256 --views 8 --seed 202 --stereo --workers 1

# MVS, phase 1: 300 steps (configs/zoo/mvs_tiny_synth.yaml: scans 1-5 train, 6 validation, seed 9);
# phase 2: 120 more steps from it with a fresh OneCycle (lr 5e-4, seed 10).
( mocha train --config configs/zoo/mvs_tiny_synth.yaml > runs/zoo/train_mvs.log 2>&1 &&
  mocha train --config configs/zoo/mvs_tiny_synth.yaml \
    init_checkpoint=runs/zoo/mvs_tiny_synth/checkpoints/step_00000300/model.safetensors \
    steps=120 optim.lr=0.0005 seed=10 val_every=60 out_dir=runs/zoo/mvs_tiny_synth_ft \
    > runs/zoo/train_mvs_ft.log 2>&1 ) &

# Stereo, phase 1: 120 steps on 96x160 crops (configs/zoo/stereo_tiny_synth.yaml: scans 1-2 train, 3 val).
mocha train --config configs/zoo/stereo_tiny_synth.yaml > runs/zoo/train_stereo.log 2>&1
# Stereo, phase 2: from phase 1, smaller crops and down-scaling to 0.43x so that the narrow synthetic
# disparity range (35-60 px at 320x256) reaches down to ~15 px (Middlebury v2 pairs: 5-60 px); seed 10.
mocha train --config configs/zoo/stereo_tiny_synth.yaml \
  init_checkpoint=runs/zoo/stereo_tiny_synth/checkpoints/step_00000120/model.safetensors \
  steps=240 optim.lr=0.0005 seed=10 val_every=80 'data.augment.crop=[64,128]' data.augment.min_scale=-1.2 \
  data.augment.max_scale=0.3 'data.augment.eraser_size=[8,24]' out_dir=runs/zoo/stereo_tiny_synth_ft \
  > runs/zoo/train_stereo_ft.log 2>&1
wait

# Export: a checkpoint's model.safetensors is the bundled file as is (it embeds the resolved config).
# MVS: phase 2's best validation |depth error| (step 60 of 120; `best/` is kept by the trainer).
cp runs/zoo/mvs_tiny_synth_ft/checkpoints/best/model.safetensors mocha_mvs/weights/mvs-tiny-synth.safetensors
# Stereo: phase 2's best validation EPE (step 160 of 240; `best/` is kept by the trainer).
cp runs/zoo/stereo_tiny_synth_ft/checkpoints/best/model.safetensors mocha_mvs/weights/stereo-tiny-synth.safetensors
