"""Evaluation without a trained model: scenes, metrics, baselines and results tables.

Modules (import what you need; only `baselines` imports torch):

* `scenes`: per window of a unified dataset, the recorded future, the agents' boxes, the map and the
  ego status, in the anchor frame; 10 Hz agent tracks for the PDM score.
* `nuscenes_metrics`: L2 and collision rate at 1/2/3 s in the ST-P3 and UniAD conventions, with the
  true footprints or either reference's own collision grid, dropping or masking partial futures.
* `pdms`: "PDMS (re-implementation)", NAVSIM v1's PDM score on the unified schema.
* `reference_planner`: the IDM planner that ego progress is normalised by.
* `baselines`: constant velocity and the ego-status MLP.
* `report`: results as JSON and a Markdown table.
"""
