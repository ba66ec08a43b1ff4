# The bundled model "mvs-tiny-synth" (mocha_mvs/weights/mvs-tiny-synth.safetensors): the tiny CPU
# MoCha-MVS (configs/mvs/tiny_cpu.yaml: small backbone, MCCV + ConvLSTM, REMP off) with 48 planes,
# trained by `mocha train` on `mocha synth` scans at 640x512 (DTU's training size), on random 320x256
# crops. The exact commands (data, training, resume, export) are in tools/train_zoo.sh; the choices
# and the curves in docs/TRAINING.md.
#   mocha synth runs/zoo/synth_mvs --scans 100 --size 640x512 --views 12 --seed 101 --train-only --lights 0 3 5
# Scans 1-98 train (12 views x 3 lights each), 99-100 validate (light 3, full 640x512 images).
# Held out: the demo renders its scan with another seed (`mocha demo`, seed 9001), never trained on.
head: mocha_mvs
model_config: ../mvs/tiny_cpu.yaml
model:
  num_depths: 48
  iters: 8
data:
  kind: dtu
  root: runs/zoo/synth_mvs
  train_scans: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21, 22, 23, 24, 25, 26, 27, 28, 29, 30, 31, 32, 33, 34, 35, 36, 37, 38, 39, 40, 41, 42, 43, 44, 45, 46, 47, 48, 49, 50, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60, 61, 62, 63, 64, 65, 66, 67, 68, 69, 70, 71, 72, 73, 74, 75, 76, 77, 78, 79, 80, 81, 82, 83, 84, 85, 86, 87, 88, 89, 90, 91, 92, 93, 94, 95, 96, 97, 98]
  val_scans: [99, 100]
  num_views: 3
  lights: [0, 3, 5]
  val_lights: [3]
  robust: true
  crop: [256, 320]
  num_workers: 0
  val_max_items: 0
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
steps: 1800
batch_size: 2
train_iters: 4
val_iters: 8
optim:
  lr: 0.0008
  pct_start: 0.05
  extra_steps: 0
precision: fp32
seed: 9
threads: 2
out_dir: runs/zoo/mvs_tiny_synth
ckpt_every: 50
keep_last: 2
val_every: 250
val_at_start: false
log_every: 10
image_every: 100000
tensorboard: false
progress: false
