#!/usr/bin/env bash
# The synthetic MVS ablation of docs/ABLATION.md, exactly as run, from the repo root.
# Eight runs of configs/ablation/mvs_synth.yaml: four rows (IGEV-MVS-equivalent, +MCA, +MCCV, +REMP),
# each row adding one MoCha component to the one before, and two seeds (9, 10) per row; the same data,
# steps and schedule everywhere. Two runs at a time, one torch thread each (2 cores); nothing else
# heavy may run meanwhile.
#
# Resumable: run the same line again. A finished run (its final checkpoint exists) is skipped, a
# stopped one resumes from its newest checkpoint, and the evaluation keeps the runs already in
# runs/ablation/results/results.json.
#
#   tools/ablation.sh            data (if missing), the eight runs, the held-out evaluation
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p runs/ablation
CFG=configs/ablation/mvs_synth.yaml
STEPS=$(sed -n 's/^steps: *//p' "$CFG")

# The bundled MVS model's training scans (tools/train_zoo.sh mvs: deterministic per seed and scan).
[ -f runs/zoo/synth_mvs/Depths_raw/scan100/depth_map_0011.pfm ] ||
  mocha synth runs/zoo/synth_mvs --scans 100 --size 640x512 --views 12 --seed 101 --train-only --lights 0 3 5 --workers 2
# Held-out evaluation scans: another seed, so other scenes, textures and rig noise; never trained on.
# 10 views at 640x512, the demo's size.
[ -f runs/ablation/heldout/scan2/cams/00000009_cam.txt ] ||
  mocha synth runs/ablation/heldout --scans 2 --size 640x512 --views 10 --seed 7001 --workers 2

run() {  # name, overrides...: a fresh run, its resume, or nothing if it has finished
  local name=$1 out=runs/ablation/$1
  shift
  if [ -f "$out/checkpoints/step_$(printf %08d "$STEPS")/model.safetensors" ]; then
    return 0
  elif ls "$out"/checkpoints/step_* > /dev/null 2>&1; then
    mocha train --config "$CFG" out_dir="$out" "$@" --resume >> "runs/ablation/$name.log" 2>&1
  else
    mocha train --config "$CFG" out_dir="$out" "$@" > "runs/ablation/$name.log" 2>&1
  fi
}
MCA=model.mca=true
MCCV="model.mca=true model.camp_volume=true"
REMP="model.mca=true model.camp_volume=true model.remp=true"
# Each worker runs one seed of every row; REMP (the slowest) first in one, last in the other, so that
# the two REMP runs do not overlap with each other more than they must.
# shellcheck disable=SC2086
( run remp_s9 $REMP seed=9; run igev_s9 seed=9; run mca_s9 $MCA seed=9; run mccv_s9 $MCCV seed=9 ) &
# shellcheck disable=SC2086
( run igev_s10 seed=10; run mca_s10 $MCA seed=10; run mccv_s10 $MCCV seed=10; run remp_s10 $REMP seed=10 ) &
wait

# Each run's final checkpoint on the held-out scans: depth error, fusion, DTU evaluation; then the
# table with the per-row means and the seed spread.
python tools/ablation_eval.py --runs runs/ablation --heldout runs/ablation/heldout \
  --names igev_s9 igev_s10 mca_s9 mca_s10 mccv_s9 mccv_s10 remp_s9 remp_s10 \
  --weights bundled=mvs-tiny-synth --views 5 --out runs/ablation/results
