# A small CPU-trainable MoCha-MVS for tests and quick experiments (not the published model):
# small backbone, narrow stems, 32 planes, 32-wide recurrent states, 2 iterations; the MCCV (mca and
# camp_volume) and the ConvLSTM on, REMP off (its fixed-width UNet alone has 2.4 M parameters; override
# remp=true to add it).
head: mocha_mvs
backbone: small
backbone_channels: [16, 24, 32, 48, 64]
freeze_backbone: false
num_depths: 32
corr_groups: 1
match_channels: 16
stem2_channels: 16
stem4_channels: 16
cost_channels: 4
spx_channels: 16
hidden_dims: [32, 32, 32]
corr_levels: 2
corr_radius: 2
mca: true
camp_volume: true
mca_windows: 4
remp: false               # REMP alone is 2.4 M parameters (fixed widths); switch on with remp=true
update: lstm
cell_aliasing: false
k_scaling: pixel_center
sweep_matrices: pose
iters: 2
depth_chunk: 8
