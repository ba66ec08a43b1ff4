# Instant MVS run (CI): 20 steps of a tiny MoCha-MVS on `mocha synth` scans.
# Make the data first:  mocha synth runs/synth_instant --scans 2 --size 96x64 --views 10 --stereo
# then:                 mocha train --config configs/instant/mvs.yaml
# The synthetic training layout is read through its full-resolution maps (Depths_raw, K of
# Cameras/ at the image size), so no IGEV resize/crop is needed at 96x64.
head: mocha_mvs
model_config: ../mvs/tiny_cpu.yaml
model:
  num_depths: 16
  iters: 2
data:
  kind: dtu
  root: runs/synth_instant
  train_scans: [1]
  val_scans: [2]
  num_views: 3
  lights: [0, 1, 2, 3, 4, 5, 6]
  val_lights: [3]
  robust: true
  num_workers: 0
  val_max_items: 4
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
steps: 20
batch_size: 2
train_iters: 2
val_iters: 2
optim:
  lr: 0.001
  pct_start: 0.1
  extra_steps: 0
precision: fp32
seed: 0
threads: 2
out_dir: runs/instant_mvs
ckpt_every: 10
keep_last: 2
val_every: 10
log_every: 5
image_every: 10
