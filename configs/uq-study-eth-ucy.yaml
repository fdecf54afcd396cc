# The uncertainty-quality study of issue 12, part (b): ETH/UCY leave-one-scene-out
# (train and validate on four scenes, test on the fifth; 8 observed / 12 future steps
# at 0.4 s), all five scenes, an `mlp` base model, three seeds. The estimators of
# part (a) except `oracle` (recorded data have no noise model) × four calibrators.
# Read with docs/uq-study.md.
name: uq-study-eth-ucy
alpha: 0.1
dataset:
  name: eth_ucy
  params:
    root: ../../shared/data/eth_ucy/raw
model:
  name: mlp
  params: {modes: 6, hidden: [128, 128]}
region: {name: box}
train:
  w2: 1.0
  epochs: 8
  batch_size: 256
  lr: 0.002
  threads: 1
matrix:
  dataset.params.scene: [eth, hotel, univ, zara1, zara2]
  seed: [7, 8, 9]
  estimator:
    - constant
    - {name: spci, params: {fit_on: train}}
    - {name: spci, params: {fit_on: validation}}
    - {name: spci, params: {joint: true}}
    - direct
    - {name: gpr, params: {variant: paper}}
    - {name: gpr, params: {variant: consistent, noise: constant}}
    - {name: gpr, params: {variant: consistent}}
  calibrator:
    - none
    - split_cp
    - {name: p_control, params: {beta: 0.01}}
    - quantile_tracker
tables:
  - {rows: [dataset.params.scene], cols: [estimator], metrics: [interval_score, nll], where: {calibrator: [p_control]}, title: "P-control: interval score and NLL per held-out scene (mean ± std over seeds)"}
  - {rows: [estimator], cols: [calibrator], metrics: [interval_score, cr]}
  - {rows: [estimator], metrics: [sigma_rank_corr, ssc_gap_speed, min_ade_1, min_fde_6], where: {calibrator: [p_control]}, title: "P-control: information in sigma and accuracy (all scenes and seeds)"}
