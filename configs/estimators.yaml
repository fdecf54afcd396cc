# Issue "uncertainty estimators" evidence: the mlp base model on the shifted synthetic
# stream, alone and with each estimator (SPCI, direct modelling, CUQDS GPR), each
# calibrated by P-control and not at all. `train.w2` = 1 trains the estimator jointly
# with the base model (L = w1·L1 + w2·L2); the extra w2 = 0 cells train the base model
# alone and fit the estimator afterwards, which shows what joint training changes.
# `constant` (sigma = 1, plain residual conformal) is the reference of the
# `uq_quality` table's interval-score skill; `oracle` (sigma from the generator's own noise
# model) is the ceiling.
name: estimators
seed: 7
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
  epochs: 8
  batch_size: 256
  lr: 0.002
  threads: 1
matrix:
  estimator: [none, constant, oracle, spci, direct, gpr, {name: gpr, params: {variant: paper}}]
  train.w2: [1.0]
  calibrator: [none, p_control]
  include:
    - {estimator: gpr, train.w2: 0.0, calibrator: none}
    - {estimator: gpr, train.w2: 0.0, calibrator: p_control}
    - {estimator: direct, train.w2: 0.0, calibrator: none}
    - {estimator: direct, train.w2: 0.0, calibrator: p_control}
tables:
  - {preset: accuracy}
  - {preset: nll_cr}
  - {preset: gpr_vs_direct}
  - {preset: uq_quality}
  - {rows: [estimator, train.w2], cols: [calibrator], metrics: [min_fde_1, min_fde_6, nll, cr, half_width_mean]}
