# highway-env scenario types that the accuracy benchmark corpus (configs/bench_highway_3s.yaml: highway, merge,
# roundabout, intersection) does not contain: highway exits, two-way roads with oncoming traffic and U-turns.
# Only the test split is used (`--stage checkpoint` scores a trained checkpoint on it beside the baselines); train
# and val are listed because every recipe has them. Sample settings and driver mix as in bench_highway_3s.yaml.
# racetrack-v0 is left out: the scene generator fails on its static obstacle vehicles (plain highway-env Vehicle
# objects without a target lane).
#
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_unseen.yaml --stage build --splits test
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_unseen.yaml --stage checkpoint \
#       --checkpoint fim_predictor/assets/fim_highway.pt
name: bench_highway_unseen
out: runs/bench_highway_unseen
sample:
  preset: highway
  future_steps: 30
  long_future_steps: 60
  demo_future_steps: 30
  max_agents: 16
  max_lanes: 64
highway:
  env_ids: [exit-v0, two-way-v0, u-turn-v0]
  episode_seconds: 20.0
  overrides:
    "*":
      future_seconds: 6.0
      window_stride_seconds: 0.5
      maneuver_focal_prob: 0.5
      driver_mix: {normal: 0.5, aggressive: 0.3, defensive: 0.2}
units_per_shard: 8
splits:
  train: {seed: 11000, episodes: [8, 8, 8]}
  val: {seed: 12000, episodes: [8, 8, 8]}
  test: {seed: 13000, episodes: [8, 20, 20]}
