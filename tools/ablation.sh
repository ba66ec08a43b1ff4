#!/usr/bin/env bash
# The synthetic MVS ablation of docs/ABLATION.md, exactly as run, from the repo root.
# Four runs of configs/ablation/mvs_synth.yaml, the same data, steps, schedule and seed; each row adds
# one MoCha component to the one before. Two runs at a time, one torch thread each (2 cores).
# As run on 2026-12-13 with the previous synthetic generator (commit d81dc70; the same commands render
# other images now) and its 160x128 zoo data; the zoo data under runs/zoo/synth_mvs is now the 640x512
# set of tools/train_zoo.sh, so this script needs its rerun on the new data first (issue 13, item 5).
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/ablation
# The bundled MVS model's training scans (deterministic per seed and scan: tools/train_zoo.sh).
[ -d runs/zoo/synth_mvs ] || mocha synth runs/zoo/synth_mvs --scans 6 --size 160x128 --views 16 --seed 101 --workers 1
# Held-out evaluation scans: another seed, so other scenes and other rig noise; never trained on.
[ -d runs/ablation/heldout ] || mocha synth runs/ablation/heldout --scans 3 --size 160x128 --views 16 --seed 7001 --workers 1

CFG=configs/ablation/mvs_synth.yaml
run() {  # name, overrides...
  local name=$1; shift
  mocha train --config "$CFG" out_dir="runs/ablation/$name" "$@" > "runs/ablation/$name.log" 2>&1
}
# REMP first: it is the slowest run, so the two workers finish close together.
( run remp model.mca=true model.camp_volume=true model.remp=true; run mccv model.mca=true model.camp_volume=true ) &
( run igev; run mca model.mca=true ) &
# The noise floor: the IGEV-MVS-equivalent row again with another seed (run beside the others).
run igev_seed10 seed=10 &
wait

# Evaluation of each run's final checkpoint on the held-out scans (depth error, fusion, DTU evaluation).
python tools/ablation_eval.py --runs runs/ablation --heldout runs/ablation/heldout --names igev igev_seed10 mca mccv remp \
  --weights bundled=mvs-tiny-synth --out runs/ablation/results
