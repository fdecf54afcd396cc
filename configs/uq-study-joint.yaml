# The uncertainty-quality study of issue 12, joint versus frozen: on part (a)'s
# stream, gpr (consistent) and direct trained with the base model at w2 ∈ {0.1, 1}
# for each `model_grad` (which mode L2 is computed on and reaches: top, winner,
# none), against w2 = 0 (the base model trained alone, the estimator fitted after).
# k = 1 and k = 6 accuracy show what joint training does to the base model. P-control.
name: uq-study-joint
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
calibrator: {name: p_control, params: {beta: 0.01}}
train:
  epochs: 8
  batch_size: 256
  lr: 0.002
  threads: 1
matrix:
  seed: [7, 8, 9]
  estimator:
    - {name: gpr, params: {model_grad: top}}
    - {name: gpr, params: {model_grad: winner}}
    - {name: gpr, params: {model_grad: none}}
    - {name: direct, params: {model_grad: top}}
    - {name: direct, params: {model_grad: winner}}
    - {name: direct, params: {model_grad: none}}
  train.w2: [0.1, 1.0]
  include:
    - {seed: 7, estimator: constant, train.w2: 0.0}
    - {seed: 7, estimator: gpr, train.w2: 0.0}
    - {seed: 7, estimator: direct, train.w2: 0.0}
    - {seed: 8, estimator: constant, train.w2: 0.0}
    - {seed: 8, estimator: gpr, train.w2: 0.0}
    - {seed: 8, estimator: direct, train.w2: 0.0}
    - {seed: 9, estimator: constant, train.w2: 0.0}
    - {seed: 9, estimator: gpr, train.w2: 0.0}
    - {seed: 9, estimator: direct, train.w2: 0.0}
tables:
  - {rows: [estimator, train.w2], metrics: [min_ade_1, min_fde_1, min_ade_6, min_fde_6, mr_6]}
  - {rows: [estimator, train.w2], metrics: [interval_score, sigma_rank_corr, nll]}
