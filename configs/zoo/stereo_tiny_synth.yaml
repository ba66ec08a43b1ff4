# The bundled model "stereo-tiny-synth" (mocha_mvs/weights/stereo-tiny-synth.safetensors): the tiny
# CPU MoCha-Stereo (configs/stereo/tiny_cpu.yaml, REMP off) trained by `mocha train` on `mocha synth
# --stereo` pairs. The exact commands are in tools/train_zoo.sh:
#   mocha synth runs/zoo/synth_stereo --scans 3 --size 320x256 --views 8 --seed 202 --stereo
#   mocha train --config configs/zoo/stereo_tiny_synth.yaml         (phase 1, 120 steps)
# then phase 2 (240 steps from phase 1 on 64x128 crops scaled down to 0.43x, lr 5e-4, seed 10; its best
# validation, step 160, is the bundled file); overrides in tools/train_zoo.sh, resolved config embedded.
# Evaluated only on real pairs (skimage's Motorcycle, ../shared/data/middlebury_v2_4pairs), never trained on.
head: mocha_stereo
model_config: ../stereo/tiny_cpu.yaml
model:
  max_disp: 64
  remp: false         # REMP's full-resolution UNet dominates the CPU step time
  iters: 4
data:
  kind: synthetic
  root: runs/zoo/synth_stereo
  train_scans: [1, 2]
  val_scans: [3]
  num_workers: 0
  val_max_items: 4
  augment:
    crop: [96, 160]
    eraser_size: [12, 36]
    yjitter: true
steps: 120
batch_size: 2
train_iters: 3
val_iters: 4
max_disp: 64
optim:
  lr: 0.001
  pct_start: 0.05
  extra_steps: 0
precision: fp32
seed: 9
threads: 1
out_dir: runs/zoo/stereo_tiny_synth
ckpt_every: 25
keep_last: 2
val_every: 60
val_at_start: false
log_every: 5
image_every: 100000
tensorboard: false
progress: false
