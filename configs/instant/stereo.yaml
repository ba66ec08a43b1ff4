# Instant stereo run (CI): 20 steps of a tiny MoCha-Stereo on `mocha synth --stereo` pairs.
# Make the data first:  mocha synth runs/synth_instant --scans 2 --size 96x64 --views 10 --stereo
# then:                 mocha train --config configs/instant/stereo.yaml
head: mocha_stereo
model_config: ../stereo/tiny_cpu.yaml
model:
  max_disp: 32        # synthetic disparities are 10-16 px at 96x64
  remp: false         # REMP's full-resolution UNet dominates the CPU step time
  iters: 2
data:
  kind: synthetic
  root: runs/synth_instant
  train_scans: [1]
  val_scans: [2]
  num_workers: 0
  augment:
    crop: [32, 64]
    eraser_size: [8, 16]   # the 50-100 px boxes of the full recipe would cover a whole 64 px crop
    yjitter: true
steps: 20
batch_size: 2
train_iters: 2
val_iters: 2
max_disp: 32
optim:
  lr: 0.001
  pct_start: 0.1
  extra_steps: 0
precision: fp32
seed: 0
threads: 2
out_dir: runs/instant_stereo
ckpt_every: 10
keep_last: 2
val_every: 10
log_every: 5
image_every: 10
