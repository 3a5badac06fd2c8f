# The converged, general FiM recipe (issue 27): one recipe over the broad highway-env corpus
# (configs/bench_highway_broad.yaml: all seven highway-env types with traffic, both traffic sides, randomised
# traffic, speeds, lane counts and drivers), its length set by a budget of samples seen.
#
# Model: the shipped model's (configs/highway.yaml with decoder.member_weights) plus decoder.fixed_mode=lane: the last
# of the six modes is the target's current speed along its lane, exact, with a learned probability, so that on
# steady driving one mode is as close as the lane-following extrapolation.
#
# Build the corpus once (both cores, about 20 min), then train; the learning curve is the same recipe at 1x, 3x and
# 10x the 85k samples the file shipped before saw:
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_broad.yaml --stage build --workers 2
#   .venv/bin/python -m fim_predictor.train --config configs/highway_broad.yaml --out runs/broad_1x_s0 --resume auto
#   .venv/bin/python -m fim_predictor.train --config configs/highway_broad.yaml --out runs/broad_3x_s0 \
#       --set "train.time_budget=256k samples" --resume auto
#   .venv/bin/python -m fim_predictor.train --config configs/highway_broad.yaml --out runs/broad_10x_s0 \
#       --set "train.time_budget=850k samples" --resume auto
# or, on a machine's own clock, --set train.time_budget=2h. Where 850k samples do not fit one sitting (one core of
# the 2-core AMD EPYC trains about 39 samples/s beside other work: 6 h), the 3x run is continued, warm-started from
# its last.pt with a second cosine cycle at half the peak rate (a warm restart):
#   .venv/bin/python -m fim_predictor.train --config configs/highway_broad.yaml --out runs/broad_10x_s0 \
#       --set train.init_from=runs/broad_3x_s0/last.pt "train.time_budget=200k samples" optim.lr=1.5e-3 \
#       optim.warmup_steps=200 train.eval_every=2000 --resume auto
# (256k + 200k = 456k samples seen in all, 5.4x; started at 250k and cut to 200k at step 2000, from a checkpoint,
# when the machine's load made 250k overrun the session; benchmarks/learning_curve.py draws it after the 3x run).
#
# Selection rule (written before any test score of this recipe was read):
# - checkpoint: best.pt, the weight average (EMA) with the lowest brier-minFDE_6 on the corpus's val split (both
#   traffic sides, all seven types), validated every 1000 steps and at the end;
# - seed: of the seeds trained at the budget that ships, the one whose best.pt has the lowest of that figure (ties:
#   the lower seed); every seed's validation and test figures are reported;
# - budget: of the runs of this recipe, the one with the most samples seen whose best.pt validates lower than every
#   run with fewer (a continuation that validates no better than its start does not replace it);
# - then its probabilities' temperature is fitted on the same val split (fim calibrate) and the file exported;
# - gate: the closed-loop study (benchmarks/closed_loop.py, parts 1 and 2, and part 2 on roundabout-v0 over traffic
#   seeds 10-39) must not show the vehicles it drives leaving the road more often than with the file it replaces,
#   on the same seeds, counted in vehicles (a tie passes); a candidate that fails ships not, and the next candidate
#   by validation is tried.
# benchmarks/ship_highway.py carries this rule out (order, calibration, gate, --ship).
# Test splits (this corpus's test split, the 3 s benchmark's, the unseen types') are read for reporting only.
out: runs/broad
model:
  preset: highway          # 32 x 20 cells of 4 m, agent in row 4: 110 m ahead
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  decoder: {head: bimamba, mamba_layers: 2, mamba_state: 8, token_stride: 3, anchor: blend, grt_query: true,
            lane_anchor: true, lane_scores: true, member_weights: true, fixed_mode: lane}
data:
  source: shards
  train: runs/bench_highway_broad/train
  val: runs/bench_highway_broad/val
  sample: {max_agents: 16, max_lanes: 48}
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-2
  schedule: cosine
  warmup_steps: 20
  min_lr_ratio: 0.05
  grad_clip: 5.0
  ema_decay: 0.98
train:
  time_budget: 85k samples  # 1x; the learning curve sets 256k and 850k
  batch_size: 16
  eval_every: 1000
  checkpoint_every: 500
  best_metric: brier-minFDE_6
  metrics_k: [6]
  seed: 0
  device: auto
  threads: 1
  num_workers: 0
log:
  tensorboard: false
  csv: true
  progress: false
