# Issue 13's diagnosis: can the tiny MVS head overfit ONE training scan? Train and validate on scan 1
# (light 3, no augmentation, 600 steps). docs/TRAINING.md ("Diagnosis") has the figures, measured with
# freeze_bn=bn2d (the old default) and freeze_bn=none (what `auto` gives from scratch):
#   mocha synth runs/diagnosis/s160 --scans 1 --size 160x128 --views 16 --seed 101
#   mocha train --config configs/diagnosis/overfit_one_scan.yaml freeze_bn=bn2d out_dir=runs/diagnosis/bn2d
#   mocha train --config configs/diagnosis/overfit_one_scan.yaml freeze_bn=none out_dir=runs/diagnosis/none
head: mocha_mvs
model_config: ../mvs/tiny_cpu.yaml
model:
  num_depths: 32
  iters: 4
data:
  kind: dtu
  root: runs/diagnosis/s160
  train_scans: [1]
  val_scans: [1]
  num_views: 3
  lights: [3]
  val_lights: [3]
  robust: false
  num_workers: 0
  val_max_items: 16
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
train_iters: 4
val_iters: 4
optim:
  lr: 0.001
  pct_start: 0.05
  extra_steps: 0
precision: fp32
seed: 9
threads: 2
out_dir: runs/diagnosis/overfit
ckpt_every: 200
keep_last: 1
val_every: 100
val_at_start: true
log_every: 20
image_every: 100000
tensorboard: false
progress: false
