# GPU check 1 (gpu-bundle/run.sh): mlp trained jointly with the gpr estimator
# (L = w1·L1 + w2·L2) on the quickstart stream (configs/quickstart.yaml's data and
# model), 2 epochs, once with train.device cpu and once with cuda. run.sh fills in
# DEVICE. threads: 0 is libtorch's default, every core.
name: gpu-mlp-gpr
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
estimator: {name: gpr}
region: {name: box}
train: {w1: 1.0, w2: 1.0, epochs: 2, batch_size: 256, lr: 0.002, device: DEVICE, threads: 0, cache: false}
matrix:
  calibrator:
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
