# Thresholds of a model version on the default config. Every gate reads a figure that the host's load
# cannot move: the INT8 action-mean RMSE, guest instruction counts (metrics/edge_count.json), the PIL
# distance ratio, and a pessimistic estimated Pi 4 step. The emulated milliseconds (edge_eval, pil)
# are recorded beside the verdicts in gate.json, not gated. The *_champion gates compare the
# candidate with the version holding alias `champion` in the MLflow registry; without one, only the
# absolute thresholds apply.
int8_rmse_max: 0.005                        # our goal (thesis INT8: 0.00860)
rmse_vs_champion_max_increase: 0.001        # a fifth of the gate: the same bundle re-evaluated gives the same RMSE
insns_vs_champion_margin: 0.03              # counts repeat within 0.2 %; a 3 % heavier model is a regression
policy_period_ms: 200.0                     # 5 Hz policy
realtime_margin: 0.5                        # pessimistic Pi 4 compute + measured communication <= 100 ms
distance_ratio_min: 0.98                    # our goal: PIL keeps >= 98 % of the host's distance
distance_ratio_vs_champion_max_drop: 0.01   # PIL episodes are seeded: the same policy drives the same route
runs: 3
