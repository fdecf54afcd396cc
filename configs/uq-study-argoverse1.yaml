# The uncertainty-quality study of issue 12, part (c): the Argoverse 1 city shift on
# the shipped sample (145 sequences: train and validate on Miami, test on Pittsburgh).
# Too few sequences to train a network, so the base model is constant velocity
# (6 modes) and every estimator is fitted post hoc on its residuals (`spci joint` needs
# a trained model and is left out). Three seeds (estimator initialisation only).
name: uq-study-argoverse1
alpha: 0.1
dataset:
  name: argoverse1
  params:
    root: ../../shared/data/argoverse1_sample/extra_sequences/data
    split: {kind: city, train: [MIA], test: [PIT], val_fraction: 0.2}
model:
  name: constant_velocity
  params: {modes: 6, window: 4}
region: {name: box}
matrix:
  seed: [7, 8, 9]
  estimator:
    - constant
    - {name: spci, params: {fit_on: train}}
    - {name: spci, params: {fit_on: validation}}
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
