# Speed-randomised highway-env scenes: the scenario types, driver mix and sample settings of the accuracy benchmark
# (configs/bench_highway_3s.yaml), with every episode's traffic slowed by one factor drawn from [0.3, 1.0]
# (fim_env.scenes.highway_config.HighwayConfig.traffic_speed_factor: every IDM vehicle's speed and target speed).
# Why: in the benchmark's corpus only 4% of highway and merge windows drive below 12 m/s; slow driving comes with the
# turns of intersections and roundabouts. The model shipped before took slow traffic on a straight multi-lane road
# (highway-env's exit-v0, a type it never saw) for turning traffic (benchmarks/RESULTS.md, "Highway exits" under
# "The shipped checkpoint, trained with slow traffic"). Here 51% of the highway windows are below 12 m/s. Its own
# seed streams: no episode is one of the benchmark's.
# Only the train split is used (extra training data of configs/highway_pretrained.yaml); val and test are listed
# because every recipe has them.
#
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_speeds.yaml --stage build \
#       --splits train --workers 2
name: bench_highway_speeds
out: runs/bench_highway_speeds
sample:
  preset: highway
  future_steps: 30
  long_future_steps: 60
  demo_future_steps: 30
  max_agents: 16
  max_lanes: 64
highway:
  env_ids: [highway-v0, merge-v0, roundabout-v0, intersection-v0]
  episode_seconds: 30.0
  overrides:
    "*":
      future_seconds: 6.0
      window_stride_seconds: 0.5
      maneuver_focal_prob: 0.5
      driver_mix: {normal: 0.5, aggressive: 0.3, defensive: 0.2}
      traffic_speed_factor: [0.3, 1.0]
    highway-v0:
      env_ranges: {vehicles_count: [20, 30], vehicles_density: [1.0, 2.0], lanes_count: [3, 4]}
    intersection-v0:
      env_ranges: {initial_vehicle_count: [8, 14], spawn_probability: [0.04, 0.1]}
units_per_shard: 8
splits:
  train: {seed: 4000, episodes: [80, 60, 60, 40]}
  val: {seed: 5000, episodes: [4, 4, 4, 4]}
  test: {seed: 6000, episodes: [4, 4, 4, 4]}
