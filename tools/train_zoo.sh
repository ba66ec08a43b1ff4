#!/usr/bin/env bash
# The exact commands that made the bundled models (mocha_mvs/weights/*.safetensors), from the repo root.
# Data: `mocha synth` is deterministic per (seed, scan), so these reproduce the training scans.
# Held out: `mocha demo` renders its scan with seed 9001 (another rig noise and other scenes).
# Training log summary: docs/TRAINING.md. Budget on the shared 2-core machine: see there.
set -euo pipefail
cd "$(dirname "$0")/.."
mocha synth runs/zoo/synth_mvs --scans 6 --size 160x128 --views 16 --seed 101 --workers 1
mocha synth runs/zoo/synth_stereo --scans 3 --size 320x256 --views 8 --seed 202 --stereo --workers 1
mocha train --config configs/zoo/mvs_tiny_synth.yaml > runs/zoo/train_mvs.log 2>&1 &
mocha train --config configs/zoo/stereo_tiny_synth.yaml > runs/zoo/train_stereo.log 2>&1 &
wait
# Export: the last checkpoint's model.safetensors is the bundled file (it embeds the resolved config).
cp runs/zoo/mvs_tiny_synth/checkpoints/step_00000300/model.safetensors mocha_mvs/weights/mvs-tiny-synth.safetensors
cp runs/zoo/stereo_tiny_synth/checkpoints/step_00000120/model.safetensors \
  mocha_mvs/weights/stereo-tiny-synth.safetensors
