# MoCha-MVS on DTU with the IGEV-MVS recipe (../shared/specs/mvs_codebases_and_dtu.md §1.3-1.6),
# with its schedule defects fixed: OneCycle advances every optimizer step (IGEV-MVS stepped it once per
# epoch, so its LR never left warm-up) and the fp16 GradScaler persists across steps.
#
#   python train_dtu.py --config configs/mvs/dtu.yaml data.root=/data/dtu_training
#   torchrun --nproc_per_node 3 train_dtu.py --config configs/mvs/dtu.yaml data.root=/data/dtu_training
#   python train_dtu.py --config configs/mvs/dtu.yaml data.root=... --resume      # after a crash
#
# Data: MVSNet's dtu_training (640x512 Rectified images, Cameras/train K for 160x128) plus the
# 1600x1200 Depths_raw maps, brought to 640x512 as IGEV-MVS does (nearest resize to 800x600, crop
# rows 44:556, cols 80:720). Scans: the standard 79 train / 18 val lists (mocha_mvs/data/splits.py).
head: mocha_mvs
model_config: mocha_mvs.yaml
data:
  kind: dtu
  root: data/dtu_training
  num_views: 5                 # reference + 4 sources drawn from the top 10 of pair.txt
  lights: [0, 1, 2, 3, 4, 5, 6]
  val_lights: [3]
  robust: true                 # random sources, scene scale U(0.8, 1.25), colour jitter 0.5 / 0.5
  num_workers: 4
  val_max_items: 0
  layout:
    pair_file: Cameras/pair.txt
    cam_dir: Cameras/train
    intrinsics_scale: 4.0
    image_file: Rectified/scan{scan}_train/rect_{view1:03d}_{light}_r5000.png
    depth_file: Depths_raw/scan{scan}/depth_map_{view:04d}.pfm
    mask_file: Depths_raw/scan{scan}/depth_visual_{view:04d}.png
    depth_transform: igev
    mask_threshold: 10
    cam_num_planes: 192        # MVSNet's "DEPTH_MIN DEPTH_INTERVAL" line -> range min + 1.06 * 2.5 * 191
    interval_scale: 1.06
# 32 epochs of 27,097 samples at a global batch of 6 (3 GPUs x batch_size 2, as IGEV-MVS's batch 6):
# 4,516 steps per epoch. With another GPU count, scale steps (or batch_size) to keep 32 epochs.
steps: 144512
batch_size: 2
train_iters: 22
val_iters: 32
loss_gamma: 0.9
optim:
  lr: 0.0002
  weight_decay: 0.00001
  eps: 0.00000001
  clip_grad: 1.0
  pct_start: 0.01
  extra_steps: 100
precision: mixed               # fp16 autocast + one GradScaler on CUDA, bf16 autocast on CPU
freeze_bn: none                # trained from scratch (no pretrained backbone is downloaded); bn2d to fine-tune
sync_bn: true
seed: 0
deterministic: false
device: auto
out_dir: runs/dtu_mocha_mvs
ckpt_every: 2000
keep_last: 3
val_every: 4516                # once per epoch, as IGEV-MVS
log_every: 50
image_every: 1000
