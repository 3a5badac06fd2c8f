# The small FiM of benchmarks/accuracy_real.py on the real 10 Hz windows (Waymo Open Motion, INTERACTION,
# CommonRoad/NGSIM): 1 s of history (10 steps, the last the current one) and 3 s of future (30 steps), the
# INTERACTION benchmark's window, which every 10 Hz recording of the shared data can give (the shortest clip,
# CommonRoad Lankershim, has 41 steps). Grid and horizon: the highway preset (32 x 20 cells of 4 m with the agent
# in row 4: 110 m ahead, 18 m behind, +-40 m to the sides, planning horizon 28), which covers 3 s at freeway speed
# (US 101); K = 6, the Waymo / INTERACTION / Argoverse convention. The architecture is that of the highway-env
# model shipped until 2026-12-21 (hidden 64, 2 context layers, Bi-Mamba x2, cv_anchor, 32 x 32 grid of 2 m), which
# the figures in benchmarks/RESULTS.md were fine-tuned from (git show 5d8fcc8:fim_predictor/assets/fim_highway.pt,
# then --init-from that file). From the file shipped now (configs/highway.yaml's model) a fine-tuning run takes
# 95.5 % of the values (every tensor whose name and shape match); those runs have not been made. The benchmark writes the train / evaluation
# shards and sets data.train, data.val, train.seed, train.epochs and, for fine-tuning, train.init_from:
#   python -m fim_predictor.train --config configs/bench_real_10hz.yaml --set data.train=<train shards> \
#       data.val=<eval shards> [--init-from fim_predictor/assets/fim_highway.pt]
# Validation runs only once, at the end (train.eval_every is larger than the run), on the first training windows
# (the benchmark's data.val): no checkpoint is picked and the evaluation windows are never read in training; the
# benchmark scores last.pt on them.
out: runs/bench_real/10hz
model:
  preset: highway
  history_steps: 10
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0, input_scale: 1.0, kinematics: false}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  decoder: {head: bimamba, mamba_layers: 2, anchor: cv, query_inputs: false, relative_scores: false}   # the architecture shipped until 2026-12-21
data:
  source: shards
  train: null
  val: null
  sample: {max_agents: 16, max_lanes: 48}
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-2
  schedule: cosine
  warmup_steps: 20
  min_lr_ratio: 0.05
  grad_clip: 5.0
train:
  epochs: 2          # the benchmark sets each dataset's own (benchmarks/accuracy_real.py: DATASETS)
  batch_size: 16
  eval_every: 1000000
  checkpoint_every: 1000000
  best_metric: brier-minFDE_6
  metrics_k: [6]
  seed: 0
  device: cpu
  num_workers: 0
  threads: 1
log:
  tensorboard: false
  csv: true
  progress: false
