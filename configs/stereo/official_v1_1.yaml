# MoCha-Stereo, official repository code ("V1.1", since 2024-11-15): the motif is computed from
# cat(left, right) and CAMP multiplies it with the raw left features. Evaluate/demo defaults.
head: mocha_stereo
mca_variant: v1.1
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
