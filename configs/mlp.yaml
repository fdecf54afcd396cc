# A trained base model on shifted synthetic data: the `mlp` model (68,974 parameters)
# trained for 8 epochs on 20,000 synthetic agents, with a constant sigma (plain
# residual conformal), calibrated three ways. The test stream drifts (noise ramps up
# threefold, the share of aggressive agents grows). Training takes about 2 s (one
# libtorch thread; the whole run about 3 s); re-running reuses the cached checkpoint
# (results/.cache/, `--retrain` forces training). One thread on purpose: on a shared
# 2-core machine libtorch's OpenMP threads oversubscribe and the same training took
# 30-140 s with `threads: 2` (results are identical either way).
name: mlp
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
estimator: {name: constant}
region: {name: box}
train:
  epochs: 8
  batch_size: 256
  lr: 0.002
  device: auto
  threads: 1
matrix:
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
