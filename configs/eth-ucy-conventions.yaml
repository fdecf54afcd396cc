# issue 23, item 2: saocp, sf_ogd and dtaci in both conventions (cuqds | reference) on
# the ETH/UCY leave-one-scene-out league of configs/eth-ucy.yaml (constant velocity,
# constant sigma, box score, seed 7), plus dtaci's FACI-S and the new calibrators.
name: eth-ucy-conventions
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
score: {name: box}
metrics: {ks: [1]}
matrix:
  dataset.params.scene: [eth, hotel, univ, zara1, zara2]
  calibrator:
    - {name: quantile_tracker}
    - {name: sf_ogd}
    - {name: sf_ogd, params: {convention: reference}}
    - {name: saocp}
    - {name: saocp, params: {convention: reference}}
    - {name: dtaci}
    - {name: dtaci, params: {convention: reference}}
    - {name: dtaci, params: {space: radius}}
    - {name: eci}
    - {name: eci, params: {variant: cutoff}}
    - {name: eci, params: {variant: integral}}
    - {name: agaci}
    - {name: nexcp}
