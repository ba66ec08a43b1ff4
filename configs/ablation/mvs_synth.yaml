# The synthetic MVS ablation (docs/ABLATION.md): the tiny CPU MVS head trained four times with the
# same data, steps, schedule and seed, one MoCha component added per row. This file is row 1, the
# IGEV-MVS-equivalent (every motif module off, IGEV-MVS's ConvGRU); tools/ablation.sh adds the
# others one override each: +MCA (model.mca=true), +MCCV (model.camp_volume=true), +REMP (model.remp=true).
# Data: the bundled model's training scans (tools/train_zoo.sh: mocha synth ... --seed 101), scans
# 1-5 train, scan 6 validates; the held-out evaluation scans are rendered with another seed.
head: mocha_mvs
model_config: ../mvs/tiny_cpu.yaml
model:
  num_depths: 32
  iters: 2
  mca: false
  camp_volume: false
  remp: false
  update: gru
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
    cam_num_planes: 192
    interval_scale: 1.06
steps: 600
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
out_dir: runs/ablation/igev
ckpt_every: 100
keep_last: 1
val_every: 100
val_at_start: false
log_every: 5
image_every: 100000
tensorboard: false
progress: false
