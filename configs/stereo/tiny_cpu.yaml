# A small CPU-trainable MoCha-Stereo for tests and quick experiments (not the published model):
# small backbone, narrow stems, 64 px disparity range, 2 iterations.
head: mocha_stereo
mca_variant: v1.1
backbone: small
backbone_channels: [16, 24, 32, 48, 64]
freeze_backbone: false
max_disp: 64
gwc_groups: 4
match_channels: 32
stem2_channels: 16
stem4_channels: 32
mca_windows: 4
hidden_dims: [32, 32, 32]
context_widths: [16, 24, 32]
corr_levels: 2
corr_radius: 2
update: lstm
cell_aliasing: true
remp: true
remp_negate_input: false
iters: 2
