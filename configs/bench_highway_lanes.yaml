# Lanes at different speeds: highway-env's highway-v0 and merge-v0 with the sample settings and driver mix of the
# accuracy benchmark (configs/bench_highway_3s.yaml), and in every episode one speed limit drawn from [8, 30] m/s
# for each lane index (fim_env.scenes.highway_config.HighwayConfig.lane_speed_limit; highway-env's IDM caps the
# target speed at the lane's limit). Why: in the benchmark's corpus every lane of a road has the same limit, so a fast
# car beside slow lanes is always an overtaker, and slowed traffic (configs/bench_highway_speeds.yaml) slows all
# lanes at once. Real roads have a fast lane beside a queue; the shipped model moved such fast drivers sideways
# (benchmarks/RESULTS.md, "Highway exits"). Its own seed streams: no episode is one of the benchmark's.
# Only the train split is used (extra training data of configs/highway_pretrained.yaml); val and test are listed
# because every recipe has them.
#
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_lanes.yaml --stage build \
#       --splits train --workers 2
name: bench_highway_lanes
out: runs/bench_highway_lanes
sample:
  preset: highway
  future_steps: 30
  long_future_steps: 60
  demo_future_steps: 30
  max_agents: 16
  max_lanes: 64
highway:
  env_ids: [highway-v0, merge-v0]
  episode_seconds: 30.0
  overrides:
    "*":
      future_seconds: 6.0
      window_stride_seconds: 0.5
      maneuver_focal_prob: 0.5
      driver_mix: {normal: 0.5, aggressive: 0.3, defensive: 0.2}
      lane_speed_limit: [8.0, 30.0]
    highway-v0:
      env_ranges: {vehicles_count: [20, 30], vehicles_density: [1.0, 2.0], lanes_count: [3, 4]}
units_per_shard: 8
splits:
  train: {seed: 7000, episodes: [100, 80]}
  val: {seed: 8000, episodes: [4, 4]}
  test: {seed: 9000, episodes: [4, 4]}
