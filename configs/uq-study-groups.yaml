# issue 19, targets: group-conditional calibration on the uq-study stream
# (configs/uq-study.yaml: the quickstart's shifted synthetic stream, mlp base model,
# seeds 7–9) with its default gpr estimator. The speed groups (last observed speed,
# 10 bins with edges at validation deciles) reach every calibrator; the marginal ones
# ignore them. Target: ssc_gap_speed <= 0.03 with CR within 0.01 of 0.9 and an
# interval score <= 1.05 × quantile_tracker's. Read with docs/calibrate.md.
name: uq-study-groups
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
estimator: gpr
region: {name: box}
train:
  w2: 1.0
  epochs: 8
  batch_size: 256
  lr: 0.002
  threads: 1
output: {plots: false}
groups:
  - {by: speed, bins: 10}
matrix:
  seed: [7, 8, 9]
  calibrator:
    - quantile_tracker
    - {name: p_control, params: {beta: 0.01}}
    - saocp
    - mondrian
    - {name: mondrian, params: {min_steps: 300}}
    - {name: mondrian, params: {calibrator: saocp}}
    - mvp
    - {name: mvp, params: {n_buckets: 200}}
    # The reference's time-series notebook runs without the count normalisation.
    - {name: mvp, params: {normalize_by_counts: false}}
    - {name: mvp, params: {normalize_by_counts: false, bound_factor: 3.0}}
tables:
  - {rows: [calibrator], metrics: [cr, ssc_gap_speed, group_gap_speed, interval_score, lce_100], title: "Group-conditional calibration on the uq-study stream (mean ± std over seeds 7, 8, 9)"}
  - {preset: conditional}
