# highway-env corpus of the GRT supervision table (the paper's Table 2; benchmarks/study.py, issue 28): 10 Hz,
# 2 s history, K = 6, prediction horizon 6 s (60 steps), and 12 s of future kept in every sample (long_future_steps
# 120) so that the GRT demonstration can be 1x, 1.5x or 2x the prediction horizon (GRT-S / M / L: 60 / 90 / 120
# steps; benchmarks/accuracy_highway.py's grt_sample_config). bench_highway_6s.yaml's windows hold 8 s (2 + 6) and
# support GRT-S only; here each window holds 14 s (2 + 12), fewer per 30 s episode (33 instead of 45 at 0.5 s).
# Everything else is bench_highway_6s.yaml's: the same env ids, traffic, drivers, focal choice and seeds. The
# prediction target is the first 6 s of the kept future in all three rows; only the GRT demonstration's length
# differs between them.
#
# Build (GRT-S/M/L train and val, test once; resumable): .venv/bin/python benchmarks/study.py --build
name: bench_highway_grt
out: runs/bench_highway_grt
sample:                    # fim_env.sample.SampleConfig: the "highway" preset with these fields replaced
  preset: highway
  future_steps: 60
  long_future_steps: 120   # 12 s: GRT-L's demonstration
  demo_future_steps: 60
  max_agents: 16
  max_lanes: 64
highway:
  env_ids: [highway-v0, merge-v0, roundabout-v0, intersection-v0]
  episode_seconds: 30.0
  overrides:               # fim_env.scenes.highway_config.HighwayConfig fields ("*" = every env id)
    "*":
      future_seconds: 12.0
      window_stride_seconds: 0.5
      maneuver_focal_prob: 0.5
      driver_mix: {normal: 0.5, aggressive: 0.3, defensive: 0.2}
    highway-v0:
      env_ranges: {vehicles_count: [20, 30], vehicles_density: [1.0, 2.0], lanes_count: [3, 4]}
    intersection-v0:
      env_ranges: {initial_vehicle_count: [8, 14], spawn_probability: [0.04, 0.1]}
units_per_shard: 8
splits:
  train: {seed: 1000, episodes: [300, 355, 550, 400]}
  val: {seed: 2000, episodes: [12, 14, 22, 16]}
  test: {seed: 3000, episodes: [30, 36, 55, 40]}
