# Argoverse 1 city shift on the shipped sample (../shared/data, 145 real sequences):
# train and validate on Miami (validation = the latest 20 % of the MIA sequences in
# time), test on Pittsburgh. Constant-velocity base model, constant sigma (plain
# residual conformal), three calibrators on the same predictions.
name: argoverse1-city-shift
seed: 7
alpha: 0.1
dataset:
  name: argoverse1
  params:
    root: ../../shared/data/argoverse1_sample/extra_sequences/data
    split: {kind: city, train: [MIA], test: [PIT], val_fraction: 0.2}
model:
  name: constant_velocity
  params: {modes: 6, window: 4}
estimator: {name: constant}
region: {name: box}
matrix:
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
