# The region study of issue 18 (docs/regions.md): the quickstart's shifted synthetic
# stream (noise ramps 1 → 3×, aggressive drivers 10 → 40 %), an `mlp` base model with
# three estimators — the default GPR (one sigma for all steps), the GPR with one sigma
# per future step, and direct modelling — trained jointly (w2 = 1), three seeds. Each
# is read through every region family at two calibrators; the flat `box` (the paper's)
# is the reference of the areas. Compare area_mean at equal coverage.
# About 10 minutes on 2 cores (the 9 trainings dominate; a re-run reuses them).
name: regions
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
train:
  w2: 1.0
  epochs: 8
  batch_size: 256
  lr: 0.002
  threads: 1
matrix:
  seed: [7, 8, 9]
  estimator:
    - gpr
    - {name: gpr, params: {per_step: true}}
    - direct
  region:
    - box
    - {name: box, params: {horizon: fitted}}
    - tube
    - {name: tube, params: {horizon: fitted}}
    - ellipse
    - modes
    - weighted
  calibrator:
    - {name: p_control, params: {beta: 0.01}}
    - quantile_tracker
tables:
  - {preset: regions}
  - {rows: [region], cols: [calibrator], metrics: [area_mean, cr], title: "Mean region area (m²) and coverage over estimators and seeds"}
