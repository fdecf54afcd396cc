# Argoverse 2 on the one shipped scenario (austin, 58 tracks, 110 timesteps). One
# scenario cannot fill three splits with the standard window (50 observed / 60 future,
# focal track only: one sample), so this config uses every track with sliding
# 2 s + 3 s windows (stride 1 s) and splits the samples in time order. For real AV2
# data use the defaults (agents: focal, stride: 0) and a directory of scenarios.
name: argoverse2
seed: 7
alpha: 0.1
dataset:
  name: argoverse2
  params:
    root: ../../shared/data/av2_sample
    agents: all
    obs_len: 20
    pred_len: 30
    stride: 10
    split: {kind: time, train: 0.6, val: 0.2, test: 0.2}
model:
  name: constant_velocity
  params: {modes: 6, window: 4}
estimator: {name: constant}
region: {name: box}
matrix:
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
