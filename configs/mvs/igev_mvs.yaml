# IGEV-MVS (gangweiX/IGEV, IGEV-MVS/) reproduced by the MoCha-MVS head with every motif module off.
# Matches ../shared/reference/igev_mvs stage by stage (tests/test_mvs_igev_fixture.py). Official
# weights: mocha convert --from igev-mvs dtu.ckpt OUT.safetensors [--timm 0.5.4] (the converter
# writes this configuration into the checkpoint).
head: mocha_mvs
backbone: mobilenetv2_100
timm_stem_act: true        # timm >= 0.6 network (ReLU6 after the stem BN); false = timm 0.5.4
freeze_backbone: false
num_depths: 64             # inverse-depth planes at 1/4, index 0 = depth_max
corr_groups: 1
match_channels: 48
stem2_channels: 32
stem4_channels: 48
cost_channels: 8
spx_channels: 32
hidden_dims: [128, 128, 128]   # 1/4, 1/8, 1/16
corr_levels: 2
corr_radius: 4
update: gru
mca: false
camp_volume: false
remp: false
k_scaling: plain           # K[:2] / 4, as IGEV-MVS (its weights were trained with it)
sweep_matrices: projection # P_src @ inv(P_ref), IGEV-MVS's float32 arithmetic
iters: 32                  # evaluate_mvs.py's default (training: 22)
depth_chunk: 8
