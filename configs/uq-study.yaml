# The uncertainty-quality study of issue 12, part (a): the quickstart's shifted
# synthetic stream (noise ramps 1 → 3×, aggressive drivers 10 → 40 %), an `mlp` base
# model, three seeds. Every estimator × four calibrators; `constant` (sigma = 1) is the
# reference of the interval-score skill, `oracle` (the generator's own noise scale)
# the ceiling. Estimators with a joint loss train with the base model (w2 = 1); the
# others take the base model trained alone (one checkpoint per seed, shared).
# Read with docs/uq-study.md. About 4 minutes on 2 cores.
name: uq-study
alpha: 0.1
dataset:
  name: synthetic
  params:
    train: 20000
    val: 5000
    test: 20000
    shift:
      - {kind: noise_ramp, from: 1.0, to: 3.0}
      - {kind: regime_mix, from: 0.1, to: 0.4}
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
  seed: [7, 8, 9]
  estimator:
    - constant
    - oracle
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
  - {preset: uq_quality}
  - {rows: [estimator], cols: [calibrator], metrics: [interval_score, nll, cr]}
  - {rows: [estimator], metrics: [sigma_rank_corr, ssc_gap_speed, min_ade_1, min_fde_1, min_ade_6, min_fde_6], title: "p_control: information in sigma and accuracy", where: {calibrator: [p_control]}}
