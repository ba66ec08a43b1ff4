# The synthetic MVS ablation (docs/ABLATION.md): the tiny CPU MVS head trained from scratch with the
# same data, steps, schedule and seed, one MoCha component added per row, two seeds per row. This file
# is row 1, the IGEV-MVS-equivalent (every motif module off, IGEV-MVS's ConvGRU); tools/ablation.sh
# adds the others one override each: +MCA (model.mca=true), +MCCV (model.camp_volume=true), +REMP
# (model.remp=true), and the second seed (seed=10).
# Data: the bundled MVS model's training scans (tools/train_zoo.sh mvs: mocha synth ... --seed 101,
# 640x512, 12 views, lights 0 3 5), scans 1-98 train, 99-100 validate; the held-out evaluation scans
# are rendered with another seed (tools/ablation.sh). The recipe is the zoo model's
# (configs/zoo/mvs_tiny_synth.yaml) at 0.6 of its pixels per step (192x256 crops) and 500 steps: eight
# runs take about 2.2 hours of the 2 cores. A first try with 128x160 crops learned too little to
# compare anything (docs/ABLATION.md, "Budget").
head: mocha_mvs
model_config: ../mvs/tiny_cpu.yaml
model:
  num_depths: 48
  iters: 8
  mca: false
  camp_volume: false
  remp: false
  update: gru
data:
  kind: dtu
  root: runs/zoo/synth_mvs
  train_scans: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87, 88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98]
  val_scans: [99, 100]
  num_views: 3
  lights: [0, 3, 5]
  val_lights: [3]
  robust: true
  crop: [192, 256]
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
steps: 500
batch_size: 2
train_iters: 4
val_iters: 8
optim:
  lr: 0.0008
  pct_start: 0.05
  extra_steps: 0
precision: fp32
seed: 9
threads: 1
out_dir: runs/ablation/igev_s9
ckpt_every: 50
keep_last: 1
val_every: 250
val_at_start: false
log_every: 10
image_every: 100000
tensorboard: false
progress: false
