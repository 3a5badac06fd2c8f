# An independent sample for the broad recipe (issue 27): the corpus of configs/bench_highway_broad.yaml with other
# seeds and another focal choice (a manoeuvring focal agent, one that changes lane or turns, with probability 0.75
# instead of 0.5), both traffic sides. Only its test split is built and read, for reporting; nothing is chosen on it.
#
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_independent.yaml --stage build \
#       --splits test --workers 2
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_independent.yaml \
#       --stage checkpoint --checkpoint RUN/best.pt
name: bench_highway_independent
out: runs/bench_highway_independent
sample:
  preset: highway
  future_steps: 30
  long_future_steps: 60
  demo_future_steps: 30
  max_agents: 16
  max_lanes: 64
highway:
  env_ids: [highway-v0, merge-v0, roundabout-v0, intersection-v0, exit-v0, two-way-v0, u-turn-v0]
  episode_seconds: 30.0
  overrides:
    "*":
      future_seconds: 6.0
      window_stride_seconds: 0.5
      maneuver_focal_prob: 0.75
      driver_mix: {normal: 0.5, aggressive: 0.3, defensive: 0.2}
      both_sides: true
      traffic_speed_factor: [0.4, 1.15]
      lane_speed_limit: [8.0, 33.0]
      lane_speed_limit_prob: 0.3
    highway-v0:
      env_ranges: {vehicles_count: [15, 40], vehicles_density: [0.7, 2.2], lanes_count: [2, 5]}
    intersection-v0:
      env_ranges: {initial_vehicle_count: [5, 16], spawn_probability: [0.03, 0.12]}
    exit-v0:
      env_ranges: {vehicles_count: [12, 30], vehicles_density: [0.8, 2.0], lanes_count: [3, 6]}
    u-turn-v0:
      episode_seconds: 20.0
units_per_shard: 8
splits:
  train: {seed: 31000, episodes: [1, 1, 1, 1, 1, 1, 1]}
  val: {seed: 32000, episodes: [1, 1, 1, 1, 1, 1, 1]}
  test: {seed: 33000, episodes: [12, 16, 20, 12, 12, 12, 20]}
