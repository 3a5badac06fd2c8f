# The broad highway-env corpus (issue 27): every highway-env scenario type that ships with traffic, both traffic
# sides, randomised traffic, speeds, lane counts and drivers, in one recipe. The converged FiM recipe
# (configs/highway_broad.yaml) trains on its train split and selects on its val split; its test split is for
# reporting only.
#
# - Types: highway, merge, roundabout, intersection, exit, two-way (oncoming traffic), U-turn. racetrack-v0 is left
#   out (the generator fails on its static obstacle vehicles); lane-keeping and parking have no traffic.
# - Both sides: every window is stored twice (HighwayConfig.both_sides), as right-hand traffic and reflected into
#   left-hand traffic (id suffix "-mirrored"); the reflection costs no simulation. Val and test hold both sides, so
#   left-hand figures are read on the same windows as right-hand ones.
# - Traffic: per episode a speed factor on all traffic in [0.4, 1.15] (congestion to free flow), per-lane speed
#   limits in [8, 33] m/s in 30% of the episodes, vehicle counts / densities / lane counts drawn per episode where
#   the env has them, per-vehicle IDM + MOBIL parameters from three driver kinds.
# - Focal agent: drawn among the vehicles that change lane or turn with probability 0.5, else uniformly.
# - Windows: 2 s history + 6 s future at 10 Hz cut every 0.5 s (the 6 s future serves GRT-M / GRT-L); the model
#   predicts the first 3 s.
# The episode counts were set from a one-episode pilot per type (windows per episode: highway 45, merge 33,
# roundabout ~25, intersection ~41, exit 45, two-way 45, U-turn 25 at 20 s) to give about 8,000 right-hand windows
# per type, before any model was trained on it; they were not tuned to any figure.
#
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_broad.yaml --stage build --workers 2
name: bench_highway_broad
out: runs/bench_highway_broad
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
      maneuver_focal_prob: 0.5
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
  train: {seed: 21000, episodes: [175, 250, 310, 190, 175, 175, 310]}
  val: {seed: 22000, episodes: [8, 10, 12, 8, 8, 8, 12]}
  test: {seed: 23000, episodes: [20, 25, 30, 20, 20, 20, 30]}
