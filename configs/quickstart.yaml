# The main job: synthetic agents whose test stream drifts (observation and process
# noise ramp up threefold, and the share of aggressive drivers grows), predicted by a
# 6-mode constant-velocity model with a constant sigma, calibrated three ways.
# Watch cr_q1..cr_q4: split CP's fixed threshold loses coverage as the shift grows,
# P-control keeps adapting.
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
  name: constant_velocity
  params: {modes: 6, window: 4}
estimator: {name: constant}
score: {name: box}
matrix:
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
