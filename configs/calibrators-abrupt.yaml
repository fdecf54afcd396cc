# Calibrator league on an abrupt shift: the test stream's noise and dynamics double at
# 30% and double again at 65% of the stream (two known change points, so recovery
# times are reported). Constant-velocity model (6 modes), constant sigma, box score.
name: calibrators-abrupt
seed: 11
alpha: 0.1
dataset:
  name: synthetic
  params:
    train: 2000
    val: 5000
    test: 20000
    shift:
      - {kind: abrupt, at: 0.3, factor: 2.0, target: both}
      - {kind: abrupt, at: 0.65, factor: 2.0, target: both}
model:
  name: constant_velocity
  params: {modes: 6, window: 4}
estimator: {name: constant}
region: {name: box}
matrix:
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control}
    - {name: quantile_tracker}
    - {name: quantile_tracker, params: {step: fixed, lr: 0.05}}
    - {name: quantile_tracker, params: {step: decaying, lr: 1.0}}
    - {name: aci}
    - {name: aci, params: {clipped: true}}
    - {name: aci, params: {window: 1000}}
    - {name: pid}
    - {name: pid, params: {scorecaster: ewma}}
    - {name: dtaci}
    - {name: sf_ogd}
    - {name: saocp}
    - {name: window_cp}
