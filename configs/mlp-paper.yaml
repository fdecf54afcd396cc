# Paper-scale timing of the `mlp` base model (issue 3 evidence): 10 epochs at batch
# 256 and one libtorch thread on the synthetic preset with the paper's Argoverse 1
# split sizes (166,470 train / 39,472 val / 39,472 test). `cache: false` so that
# every run trains (the measurement is the training). Measure with
#   /usr/bin/time -v target/release/cuqds run configs/mlp-paper.yaml --quiet
# ("Elapsed (wall clock) time" and "Maximum resident set size").
name: mlp-paper
seed: 7
alpha: 0.1
dataset:
  name: synthetic
  params: {preset: paper}
model:
  name: mlp
estimator: {name: constant}
region: {name: box}
calibrator: {name: p_control}
train:
  epochs: 10
  batch_size: 256
  threads: 1
  device: cpu
  cache: false
