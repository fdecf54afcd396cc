# The paper's experiment structure (CUQDS, AAAI 2025, tables 1-5) on the paper-scale
# synthetic preset (166,470 train / 39,472 validation / 39,472 test samples, the size
# of the paper's Argoverse 1 split), with a shifting test stream:
#   every available base model × {alone, +SPCI, +CUQDS (gpr)} × {none, split_cp, p_control},
#   plus the direct-modelling ablation (DM) next to GPR.
# Base models without a joint loss share one trained checkpoint (alone and +SPCI);
# +gpr and +direct are trained jointly with their estimator. Long: run it with
# `--resume` (and `--jobs`/`--shard`/`cuqds slurm` on bigger machines).
name: paper
seed: 7
alpha: 0.1
dataset:
  name: synthetic
  params:
    preset: paper
    shift:
      - {kind: noise_ramp, from: 1.0, to: 2.5}
      - {kind: regime_mix, from: 0.1, to: 0.4}
      - {kind: abrupt, at: 0.6, factor: 1.5, target: dynamics}
region: {name: box}
train:
  w1: 1.0
  w2: 1.0
  epochs: 4
  batch_size: 512
  lr: 0.002
  threads: 1
matrix:
  model: [constant_velocity, linear, mlp, gru, transformer]
  estimator: [none, spci, gpr]
  calibrator: [none, split_cp, p_control]
  include:
    - {model: constant_velocity, estimator: direct, calibrator: p_control}
    - {model: linear, estimator: direct, calibrator: p_control}
    - {model: mlp, estimator: direct, calibrator: p_control}
    - {model: gru, estimator: direct, calibrator: p_control}
    - {model: transformer, estimator: direct, calibrator: p_control}
  exclude:
    # the base model alone has no uncertainty to calibrate: one cell is enough
    - {estimator: none, calibrator: split_cp}
    - {estimator: none, calibrator: p_control}
tables:
  - {preset: accuracy}
  - {preset: nll_cr}
  - {preset: uc}
  - {preset: gpr_vs_direct}
  - {preset: cp_vs_pcontrol}
