# The bundled model "stereo-tiny-synth" (mocha_mvs/weights/stereo-tiny-synth.safetensors): the tiny
# CPU MoCha-Stereo (configs/stereo/tiny_cpu.yaml: small backbone, MCCV with MCA v1.1, REMP off) with a
# 192 px disparity range, trained by `mocha train` on `mocha synth --stereo` pairs of the DTU-like rig
# at 640x512 with baselines of 4-100 mm (disparities ~5-230 px), on random 256x320 crops scaled by
# 0.5-1.23x. The exact commands (data, training, resume, export) are in tools/train_zoo.sh; the choices
# and the curves in docs/TRAINING.md.
#   mocha synth runs/zoo/synth_stereo --scans 100 --size 640x512 --views 8 --seed 202 --stereo --train-only \
#     --lights 3 --baseline-range 4 100
# Scans 1-98 train (8 pairs each), 99-100 validate (16 full 640x512 pairs).
# Evaluated only on real pairs (skimage's Motorcycle, ../shared/data/middlebury_v2_4pairs), never trained on.
head: mocha_stereo
model_config: ../stereo/tiny_cpu.yaml
model:
  max_disp: 192
  remp: false         # REMP's full-resolution UNet would add ~60 % to the CPU step time
  iters: 8
data:
  kind: synthetic
  root: runs/zoo/synth_stereo
  train_scans: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87, 88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98]
  val_scans: [99, 100]
  num_workers: 0
  val_max_items: 0
  augment:
    crop: [256, 320]
    min_scale: -1.0
    max_scale: 0.3
    eraser_size: [25, 75]
    yjitter: true
steps: 1500
batch_size: 2
train_iters: 4
val_iters: 8
max_disp: 192
optim:
  lr: 0.0008
  pct_start: 0.05
  extra_steps: 0
precision: fp32
seed: 9
threads: 2
out_dir: runs/zoo/stereo_tiny_synth
ckpt_every: 50
keep_last: 2
val_every: 250
val_at_start: false
log_every: 10
image_every: 100000
tensorboard: false
progress: false
