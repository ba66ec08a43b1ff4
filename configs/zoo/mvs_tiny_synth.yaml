# The bundled model "mvs-tiny-synth" (mocha_mvs/weights/mvs-tiny-synth.safetensors): the tiny CPU
# MoCha-MVS (configs/mvs/tiny_cpu.yaml: small backbone, MCA + MCCV + ConvLSTM, REMP off) trained by
# `mocha train` on `mocha synth` scans. The exact commands are in tools/train_zoo.sh:
#   mocha synth runs/zoo/synth_mvs --scans 6 --size 160x128 --views 16 --seed 101
#   mocha train --config configs/zoo/mvs_tiny_synth.yaml            (phase 1, 300 steps)
# then phase 2 (120 steps from phase 1, lr 5e-4, seed 10; its best validation, step 60, is the bundled
# file); the overrides are in tools/train_zoo.sh and the resolved config is embedded in the weights.
# Held out: the demo renders its scan with another seed (`mocha demo`, seed 9001), never trained on.
head: mocha_mvs
model_config: ../mvs/tiny_cpu.yaml
model:
  num_depths: 32
  iters: 2
data:
  kind: dtu
  root: runs/zoo/synth_mvs
  train_scans: [1, 2, 3, 4, 5]
  val_scans: [6]
  num_views: 3
  lights: [0, 1, 2, 3, 4, 5, 6]
  val_lights: [3]
  robust: true
  num_workers: 0
  val_max_items: 6
  layout:
    pair_file: Cameras/pair.txt
    cam_dir: Cameras
    intrinsics_scale: 1.0
    image_file: Rectified/scan{scan}_train/rect_{view1:03d}_{light}_r5000.png
    depth_file: Depths_raw/scan{scan}/depth_map_{view:04d}.pfm
    mask_file: Depths_raw/scan{scan}/depth_visual_{view:04d}.png
    depth_transform: none
    num_depths: 192
    interval_scale: 1.06
steps: 300
batch_size: 2
train_iters: 2
val_iters: 2
optim:
  lr: 0.001
  pct_start: 0.05
  extra_steps: 0
precision: fp32
seed: 9
threads: 1
out_dir: runs/zoo/mvs_tiny_synth
ckpt_every: 25
keep_last: 2
val_every: 100
val_at_start: false
log_every: 5
image_every: 100000
tensorboard: false
progress: false
