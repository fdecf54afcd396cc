# The region study of issue 18 on real pedestrians (docs/regions.md): ETH/UCY leave one
# scene out (train and validate on four scenes, test on the fifth; 8 observed / 12
# future steps at 0.4 s), constant velocity with a constant sigma, so that the region's
# shape alone carries the uncertainty: every region family at two calibrators. Seeds
# do not change constant velocity, so one seed is the whole study. A few seconds.
name: regions-eth-ucy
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
metrics: {ks: [1]}
matrix:
  dataset.params.scene: [eth, hotel, univ, zara1, zara2]
  region:
    - box
    - {name: box, params: {horizon: fitted}}
    - tube
    - {name: tube, params: {horizon: fitted}}
    - ellipse
    - weighted
  calibrator:
    - {name: p_control, params: {beta: 0.01}}
    - quantile_tracker
tables:
  - {rows: [dataset.params.scene, region], cols: [calibrator], metrics: [cr, area_mean, horizon_gap], title: "ETH/UCY: coverage and mean area (m²) per held-out scene"}
