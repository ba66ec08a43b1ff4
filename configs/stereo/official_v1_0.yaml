# MoCha-Stereo "V1.0" (code of 2024-07, the layout of the released mocha-stereo.pth): the motif is
# computed from the high-passed left features and CAMP multiplies it with those. Otherwise as V1.1.
head: mocha_stereo
mca_variant: v1.0
backbone: tf_efficientnetv2_l
freeze_backbone: true
max_disp: 192          # 48 levels at 1/4
gwc_groups: 8
match_channels: 96
stem2_channels: 32
stem4_channels: 128
mca_windows: 4
hidden_dims: [128, 128, 128]   # 1/4, 1/8, 1/16
context_widths: [64, 96, 128]  # context net: full res, 1/2, 1/4 and below
corr_levels: 2
corr_radius: 4
update: lstm
cell_aliasing: true    # upstream's c = h_prev; keep for the official weights
remp: true
remp_negate_input: false
iters: 16              # the paper's setting (author, issue #27); upstream scripts default to 32
