# issue 19, item 3: every calibrator on every ETH/UCY scene. Leave one scene out
# (train and validate on four scenes, test on the fifth; Social-GAN windowing, 8
# observed / 12 future steps at 0.4 s), constant velocity, constant sigma, `box`,
# seed 7, alpha 0.1 — the league of configs/eth-ucy.yaml and eth-ucy-conventions.yaml.
# Every registered calibrator with its defaults, the parameter sets of the conventions
# league, and the group-conditional ones. The groups (last speed in 5 bins and the
# heading change over the history in 3, edges at validation quantiles) are passed to
# every calibrator; those that ignore groups give exactly their marginal results.
# The bar (docs/calibrate.md, "The ETH/UCY league"; src/metrics.rs, `bar`): CR within
# 0.01 of 0.9, LCE_100 <= 0.10 and <= 1 % infinite intervals, on all five scenes. The
# league table's `bar` column marks each cell, the `bar` preset shows calibrator x scene.
# About 45 s on 2 shared cores (spci is most of it).
name: eth-ucy-league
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
output: {plots: false}
groups:
  - {by: speed, bins: 5}
  - {by: heading, bins: 3}
matrix:
  dataset.params.scene: [eth, hotel, univ, zara1, zara2]
  calibrator:
    - {name: none}
    - {name: split_cp}
    - {name: p_control, params: {beta: 0.01}}
    - {name: quantile_tracker}
    - {name: quantile_tracker, params: {step_window: exclusive, q0: 0.0}}
    - {name: aci}
    - {name: aci, params: {clipped: true}}
    - {name: pid}
    - {name: dtaci}
    - {name: dtaci, params: {convention: reference}}
    - {name: dtaci, params: {space: radius}}
    - {name: sf_ogd}
    - {name: sf_ogd, params: {convention: reference}}
    - {name: saocp}
    - {name: saocp, params: {convention: reference}}
    - {name: window_cp}
    - {name: spci}
    - {name: eci}
    - {name: eci, params: {variant: cutoff}}
    - {name: eci, params: {variant: integral}}
    - {name: agaci}
    - {name: nexcp}
    - {name: mondrian}
    - {name: mondrian, params: {calibrator: {name: dtaci, params: {space: radius}}}}
    - {name: mondrian, params: {calibrator: saocp}}
    - {name: mvp}
    - {name: mvp, params: {n_buckets: 200}}
    - {name: mvp, params: {normalize_by_counts: false}}
    - {name: mvp, params: {normalize_by_counts: false, bound_factor: 3.0}}
    # issue 19's target: the quantile tracker on ln(score). Its default lr 0.5 was
    # chosen after a sweep on this league (docs/calibrate.md); lr 0.7 also meets the
    # bar at alpha 0.05 and 0.2.
    - {name: log_tracker}
    - {name: log_tracker, params: {lr: 0.7}}
tables:
  - rows: [calibrator]
    cols: [dataset.params.scene]
    metrics: [cr, lce_100, infinite_share, interval_score]
    title: "ETH/UCY league: CR / LCE_100 / infinite share / interval score"
  - {preset: conditional}
  - {preset: bar}
