# highway-env accuracy benchmark corpus, 3 s future (issue 7): the recipe read by benchmarks/accuracy_highway.py.
#
# 10 Hz, 2 s history, K = 6, prediction horizon 3 s (30 steps). Windows are cut 2 s + 6 s long so that the same
# scenes also carry the 6 s long future that GRT-M / GRT-L supervision needs (long_future_steps 60); the metrics
# use the first 30 future steps. Separate seed streams per split: no train episode is a val or test episode.
#
# Scenario mix (episodes per env id, the mix weight) is weighted toward roundabouts, intersections and merges, and
# the focal agent is drawn among the vehicles that change lane or turn with probability 0.5 (maneuver_focal_prob;
# the generator's default is 0.25). Mixed driver profiles (fim_env/scenes/highway_config.py: normal /
# aggressive / defensive, per-vehicle randomised IDM + MOBIL parameters). Measured on the test split (see
# benchmarks/sections/accuracy_highway.md): constant velocity misses (FDE > 2 m at 3 s) far more than the 30%
# the issue asks for. The mix was set once from a pilot and not tuned to any model's figures.
#
# Build + baselines + training:  .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_3s.yaml
name: bench_highway_3s
out: runs/bench_highway_3s
sample:                    # fim_env.sample.SampleConfig: the "highway" preset with these fields replaced
  preset: highway
  future_steps: 30
  long_future_steps: 60    # GRT-L = 2 x 30 steps
  demo_future_steps: 30
  max_agents: 16
  max_lanes: 64
highway:
  env_ids: [highway-v0, merge-v0, roundabout-v0, intersection-v0]
  episode_seconds: 30.0
  overrides:               # fim_env.scenes.highway_config.HighwayConfig fields ("*" = every env id)
    "*":
      future_seconds: 6.0
      window_stride_seconds: 0.5
      maneuver_focal_prob: 0.5
      driver_mix: {normal: 0.5, aggressive: 0.3, defensive: 0.2}
    highway-v0:
      env_ranges: {vehicles_count: [20, 30], vehicles_density: [1.0, 2.0], lanes_count: [3, 4]}
    intersection-v0:
      env_ranges: {initial_vehicle_count: [8, 14], spawn_probability: [0.04, 0.1]}
units_per_shard: 8
# Episodes per env id (order of env_ids). Pilot yields per 30 s episode at 0.5 s stride: ~46 highway, ~31 merge,
# ~25 roundabout, ~41 intersection windows, i.e. a sample mix of about 25 / 20 / 25 / 30 % (the 3 s train build
# came out at 24 / 19 / 32 / 25 %: fewer windows per highway episode than the pilot, more per roundabout one).
splits:
  train: {seed: 1000, episodes: [300, 355, 550, 400]}   # 57,092 samples as built (>= 50,000 asked)
  val: {seed: 2000, episodes: [12, 14, 22, 16]}          # 2,289
  test: {seed: 3000, episodes: [30, 36, 55, 40]}         # 5,591
