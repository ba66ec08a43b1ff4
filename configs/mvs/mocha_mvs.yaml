# MoCha-MVS: IGEV-MVS plus the MoCha-Stereo components, one switch each (the ablation
# IGEV-MVS -> +MCA -> +MCCV (mca + camp_volume) -> +REMP is one line each; update: lstm is MoCha's update
# operator).
# No MoCha-MVS weights were ever published; this configuration is for training.
head: mocha_mvs
backbone: mobilenetv2_100
timm_stem_act: true
freeze_backbone: false
num_depths: 64
corr_groups: 1
match_channels: 48
stem2_channels: 32
stem4_channels: 48
cost_channels: 8
spx_channels: 32
hidden_dims: [128, 128, 128]
corr_levels: 2
corr_radius: 4
mca: true                  # MCA: the motif-projected reference 1/8, 1/16 features gate the hourglass
camp_volume: true          # the CAMP-guided volume: the motif-projected 1/4 map gates the correlation volume
mca_windows: 4
remp: true                 # REMP with the view-weighted multi-view reconstruction error
update: lstm               # MoCha's ConvLSTM (Mogrifier at 1/16); gru = IGEV-MVS
cell_aliasing: false
k_scaling: plain
sweep_matrices: projection
iters: 32
depth_chunk: 8
