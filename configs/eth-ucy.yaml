# ETH/UCY leave-one-scene-out: train and validate on four scenes, test on the fifth
# (Social-GAN windowing, 8 observed / 12 future steps at 0.4 s). The matrix runs the
# five held-out scenes × three calibrators; the constant-velocity predictions are
# computed once per scene and shared by its calibrators.
name: eth-ucy
seed: 7
alpha: 0.1
dataset:
  name: eth_ucy
  params:
    root: ../../shared/data/eth_ucy/raw
model:
  name: constant_velocity
  params: {modes: 1, window: 2}
estimator: {name: constant}
region: {name: box}
metrics: {ks: [1]}
matrix:
  dataset.params.scene: [eth, hotel, univ, zara1, zara2]
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
