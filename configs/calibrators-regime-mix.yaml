# Calibrator league on a gradual regime shift: the share of aggressive agents (faster,
# sharper turns, noisier) grows from 10% to 60% over the test stream. No change points
# (recovery is not reported). Constant-velocity model (6 modes), constant sigma, box score.
name: calibrators-regime-mix
seed: 13
alpha: 0.1
dataset:
  name: synthetic
  params:
    train: 2000
    val: 5000
    test: 20000
    shift:
      - {kind: regime_mix, from: 0.1, to: 0.6}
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
