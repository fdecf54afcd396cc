# The base models side by side on the default shifted synthetic data (the data of
# configs/mlp.yaml: 20,000 / 5,000 / 20,000 samples, noise ramping up threefold and
# the share of aggressive agents growing along the test stream). Accuracy only: the
# estimator is a constant sigma and there is no calibrator. Each learned model is
# trained once (30 epochs of batch 128, one libtorch thread) and cached; `linear` is fitted in
# closed form. docs/models.md reports the table this prints.
name: models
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
estimator: {name: constant}
region: {name: box}
calibrator: {name: none}
train:
  epochs: 30
  batch_size: 128
  lr: 0.002
  threads: 1
matrix:
  model:
    - {name: constant_velocity, params: {modes: 6, window: 4}}
    - {name: linear}
    - {name: mlp}
    - {name: gru}
    - {name: transformer}
tables:
  - {preset: accuracy}
