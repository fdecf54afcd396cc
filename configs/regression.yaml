# A small, fast experiment whose metrics are committed as a baseline
# (results/baselines/regression.yaml); the test suite runs it and `cuqds check`s it, so
# any change in data generation, models, scores, calibrators or metrics shows up.
name: regression
seed: 11
alpha: 0.1
dataset:
  name: synthetic
  params:
    train: 500
    val: 1000
    test: 3000
    shift: [{kind: abrupt, at: 0.5, factor: 2.5}, {kind: periodic, period: 0.25, amplitude: 0.3}]
model: {name: constant_velocity, params: {modes: 6, window: 4}}
matrix:
  score: [box, tube]
  calibrator: [none, split_cp, {name: p_control, params: {beta: 0.02}}]
