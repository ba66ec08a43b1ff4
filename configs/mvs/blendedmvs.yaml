# MoCha-MVS fine-tuned on BlendedMVS (low-res release) from a DTU checkpoint, for Tanks and Temples.
#
#   mocha train --config configs/mvs/blendedmvs.yaml data.root=/data/BlendedMVS/dataset_low_res \
#       init_checkpoint=runs/dtu_mocha_mvs/checkpoints/best/model.safetensors
#   torchrun --nproc_per_node 3 train_dtu.py --config configs/mvs/blendedmvs.yaml data.root=...   # 3 GPUs
#   mocha train --config configs/mvs/blendedmvs.yaml data.root=... --resume                      # after a crash
#
# Where each number comes from (docs/DATASETS.md, "BlendedMVS"). No code among IGEV-MVS, IterMVS and
# MVSNet publishes a DTU -> BlendedMVS fine-tuning command: IGEV-MVS ships a BlendedMVS loader
# (gangweiX/IGEV, IGEV-MVS/datasets/blendedmvs.py) that its one training script
# (IGEV-MVS/train_mvs.py) drives with its DTU settings; IterMVS (FangjinhuaWang/IterMVS,
# train_blend.sh) and MVSNet (YoYo000/MVSNet, README.md, mvsnet/train.py) train on BlendedMVS from
# scratch. The fine-tuning schedule is therefore TransMVSNet's DTU -> BlendedMVS one
# (megvii-research/TransMVSNet, scripts/train_bld_fintune.sh), which agrees with those where they overlap.
head: mocha_mvs
model_config: mocha_mvs.yaml   # must be the architecture the DTU checkpoint was trained with (configs/mvs/dtu.yaml's)
# configs/mvs/dtu.yaml's best checkpoint (out_dir runs/dtu_mocha_mvs). Loaded strictly: its tensors must
# fit model_config, so the plane count (model.num_depths: 64 in mocha_mvs.yaml) stays the DTU run's.
init_checkpoint: runs/dtu_mocha_mvs/checkpoints/best/model.safetensors
data:
  kind: blendedmvs
  root: data/BlendedMVS/dataset_low_res
  num_views: 5                 # IGEV-MVS train_mvs.py: 5 views for every training set
  robust: true                 # IGEV-MVS blendedmvs.py: random sources, scene scale U(0.8, 1.25), colour jitter 0.5 / 0.5
  num_workers: 4
  val_max_items: 0
  crop: []                     # full 768x576 frames: IGEV-MVS blendedmvs.py img_wh=(768, 576), MVSNet README
  val_crop: []                 #   --max_w 768 --max_h 576; both are multiples of 32, so nothing is cut
  blendedmvs:
    train_list: training_list.txt    # the official lists of the low-res release: 106 training PIDs
    val_list: validation_list.txt    #   and 7 validation PIDs (the current BlendedMVS_training.txt is found too)
    image_size: [768, 576]
    scale_to: 100.0            # IGEV-MVS blendedmvs.py: each scan rescaled to DEPTH_MIN = 100
# 16 epochs (TransMVSNet --epochs=16; IterMVS train_blend.sh --epochs 16 as well) at a global batch of 6
# (3 processes x batch_size 2, IGEV-MVS's batch 6 and configs/mvs/dtu.yaml's). The release has about
# 17k views in 113 scenes, so about 16k training items; 16 x 16,000 / 6 = 42,667 steps. The exact count
# is len() of the training set (docs/DATASETS.md); with another item count or GPU count, rescale steps.
steps: 42667
batch_size: 2
train_iters: 22                # IGEV-MVS train_mvs.py --iteration 22
val_iters: 32                  # as configs/mvs/dtu.yaml (mocha_mvs.yaml's iters)
loss_gamma: 0.9
optim:
  lr: 0.0002                   # TransMVSNet --lr=0.0002, which is also IGEV-MVS train_mvs.py's --lr
  weight_decay: 0.00001        # IGEV-MVS train_mvs.py --wd
  eps: 0.00000001
  clip_grad: 1.0               # IGEV-MVS train_mvs.py clip_grad_norm_(..., 1.0)
  pct_start: 0.01              # IGEV-MVS train_mvs.py OneCycleLR(pct_start=0.01, linear)
  extra_steps: 100
precision: mixed
freeze_bn: bn2d                # from weights, as upstream fine-tunes (what `auto` resolves to here)
sync_bn: true
seed: 0
deterministic: false
device: auto
out_dir: runs/blendedmvs_mocha_mvs
ckpt_every: 2000
keep_last: 3
val_every: 2667                # about once per epoch
log_every: 50
image_every: 1000
