# GPU check 3 (gpu-bundle/run.sh): the example model of scripts/export_model.py,
# exported on the GPU machine by its own python once for the CPU and once for CUDA
# (same seeded weights), run by the bundled engine with train.device cpu / cuda.
# run.sh fills in DEVICE and MODEL (the .pt2 package for that device).
name: gpu-torch-export
seed: 7
alpha: 0.1
dataset: {name: synthetic, params: {train: 2000, val: 2000, test: 20000, obs_len: 8, pred_len: 12}}
model: {name: torch_export, params: {path: MODEL, modes: 6, batch_size: 4096}}
estimator: {name: constant}
region: {name: box}
train: {device: DEVICE, threads: 0, cache: false}
matrix:
  calibrator: [split_cp]
