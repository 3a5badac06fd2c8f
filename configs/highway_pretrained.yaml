# The recipe of the shipped pretrained checkpoint (fim_predictor/assets/fim_highway.pt): the model of
# configs/highway.yaml with decoder.member_weights on (the refinement starts from a learned weighting of each
# cluster's proposals; at this scale it refines, on the quickstart's budget it did not pay, benchmarks/RESULTS.md),
# trained on three folders read as one split:
# - the first 1,200 training episodes of the highway-env accuracy benchmark's corpus (configs/bench_highway_3s.yaml:
#   highway / merge / roundabout / intersection, mixed drivers, 2 s history + 3 s future at 10 Hz; its val and test
#   splits have their own seed streams, so the test split stays held out): 42,715 windows;
# - 240 episodes of the same four types with each episode's traffic slowed by a factor in [0.3, 1]
#   (configs/bench_highway_speeds.yaml, own seeds): 9,757 windows. Without them the model took slow traffic on a
#   straight multi-lane road for turning traffic and lost on highway exits, a type it never saw;
# - 180 episodes of highway-v0 and merge-v0 with a speed limit in [8, 30] m/s drawn for each lane
#   (configs/bench_highway_lanes.yaml, own seeds): 7,358 windows. Without them a fast car beside slower lanes
#   was planned across those lanes.
#   .venv/bin/python benchmarks/accuracy_highway.py --future 3s --stage build --build-limit 1200 \
#       --out runs/bench_highway_3s_1200
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_speeds.yaml --stage build \
#       --splits train
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_lanes.yaml --stage build \
#       --splits train
#   .venv/bin/python -m fim_predictor.train --config configs/highway_pretrained.yaml --resume auto
# then the probabilities' temperature is fitted on the benchmark's validation split and the weights (no optimiser
# state) are exported:
#   .venv/bin/fim calibrate --checkpoint runs/pretrained/best.pt --data runs/bench_highway_3s_1200/val \
#       --out runs/pretrained/calibrated.pt
#   .venv/bin/python -m fim_predictor.export runs/pretrained/calibrated.pt fim_predictor/assets/fim_highway.pt
# and scored on the benchmark's test split and on the types it never saw, group by group, beside the baselines:
#   .venv/bin/python benchmarks/accuracy_highway.py --future 3s --out runs/bench_highway_3s_1200 \
#       --stage checkpoint --checkpoint fim_predictor/assets/fim_highway.pt
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_unseen.yaml --stage build \
#       --splits test
#   .venv/bin/python benchmarks/accuracy_highway.py --recipe configs/bench_highway_unseen.yaml --stage checkpoint \
#       --checkpoint fim_predictor/assets/fim_highway.pt
# The seed: seeds 0 and 1 were trained side by side, and the one with the better validation brier-minFDE_6 at the
# last step (1.707 against 1.808) ships. Training took about 55 min on one thread of the 2-core AMD EPYC
# (2026-12-24, code of 3acb8f5, the other core training the other seed). Metrics in benchmarks/RESULTS.md ("The
# shipped checkpoint, trained with lanes at different speeds"): brier-minFDE_6 1.841 on the 5,591 test windows
# against 2.278 for the 6-mode lane heuristic (0.81x), ahead of it on every scenario type and on each of the three
# unseen types (0.77x overall). Seed 2, trained after the choice (validation 1.709), is ahead on every type too;
# seed 0 loses roundabouts (1.09x). On a 2-core AMD EPYC with AVX-512 the same recipe trains in 22-23 min and the
# same seeds train other models (RESULTS.md, ninth pass): seed 1 there validates better (1.687) but drives off the
# road in closed-loop roundabouts far more often (41% against 1%), so it was not shipped.
out: runs/pretrained
model:
  preset: highway          # 32 x 20 cells of 4 m, agent in row 4: 110 m ahead
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  decoder: {head: bimamba, mamba_layers: 2, mamba_state: 8, token_stride: 3, anchor: blend, grt_query: true,
            lane_anchor: true, lane_scores: true, member_weights: true}
data:
  source: shards
  train: [runs/bench_highway_3s_1200/train, runs/bench_highway_speeds/train, runs/bench_highway_lanes/train]
  val: runs/bench_highway_3s_1200/val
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
  epochs: 2
  max_steps: 5340           # the steps of 2 epochs of the benchmark's 42,715 windows (1.4 epochs of the three folders)
  batch_size: 16
  eval_every: null          # validate at the end of each epoch
  checkpoint_every: 500
  best_metric: brier-minFDE_6
  metrics_k: [6]
  seed: 1
  device: auto
  threads: 1
  num_workers: 0
log:
  tensorboard: false
  csv: true
  progress: false
