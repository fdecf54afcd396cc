# The main job: the whole CUQDS pipeline on built-in synthetic data.
#
# Synthetic agents whose test stream drifts (observation and process noise ramp up
# threefold, and the share of aggressive drivers grows from 10 % to 40 %). An `mlp`
# base model (6 modes) is trained jointly with the CUQDS Gaussian-process estimator
# (L = w1·L1 + w2·L2) — its default, `variant: consistent`, and the method as
# published, `variant: paper` (docs/uq-study.md says why they differ) — and, for
# comparison, alone with the SPCI residual-window estimator. Each is calibrated four
# ways: not at all, split conformal, CUQDS P-control, and the SPCI quantile-forest
# calibrator. Watch cr_q1..cr_q4: split CP's fixed threshold loses coverage as the
# shift grows, the online calibrators keep adapting; and the interval score: at the
# same coverage, an informative sigma gives narrower intervals.
# About a minute on 2 cores (a re-run reuses the cached trained models).
name: quickstart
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
  w1: 1.0
  w2: 1.0
  epochs: 8
  batch_size: 256
  lr: 0.002
  # One libtorch thread: on 2 cores more threads oversubscribe (results are identical).
  threads: 1
matrix:
  estimator: [gpr, {name: gpr, params: {variant: paper}}, spci]
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
    - {name: spci}
tables:
  - {preset: accuracy}
  - {preset: nll_cr}
  - {preset: uc}
  - {preset: cp_vs_pcontrol}
  - {rows: [estimator], cols: [calibrator], metrics: [interval_score, sigma_rank_corr], where: {calibrator: [p_control, split_cp]}, title: "Does sigma carry information? (interval score: lower is better)"}
