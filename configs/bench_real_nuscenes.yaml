# The nuScenes model of benchmarks/accuracy_real.py: configs/bench_nuscenes.yaml (2 Hz, 4 past keyframes + the
# current one, 12 future = 6 s, K = 10, the architecture of the highway-env model shipped until 2026-12-21, whose
# file the figures were fine-tuned from: git show 5d8fcc8:fim_predictor/assets/fim_highway.pt) on the grid of the 10 Hz
# datasets (configs/bench_real_10hz.yaml, the highway preset's): 32 x 20 cells of 4 m with the agent in row 4,
# 110 m ahead, planning horizon 28 moves. The nuScenes preset's 25 x 25 cells of 2 m see 40 m ahead: 26.5 % of the
# training and 37.5 % of the evaluation targets of the benchmark's split end their 6 s off that grid, against 0.2 %
# and 0.0 % here. The benchmark writes the train / evaluation shards and sets data.train, data.val, train.seed,
# train.epochs and, for fine-tuning, train.init_from (fim_predictor/assets/fim_highway.pt).
# Validation runs only once, at the end (train.eval_every is larger than the run), on the first training windows
# (the benchmark's data.val): no checkpoint is picked and the evaluation windows are never read in training; the
# benchmark scores last.pt on them.
out: runs/bench_real/nuscenes
model:
  preset: nuscenes
  grid: {height: 32, width: 20, resolution: 4.0, agent_cell: [4, 10], plan_horizon: 28}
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
  epochs: 1
  batch_size: 16
  eval_every: 1000000
  checkpoint_every: 1000000
  best_metric: brier-minFDE_10
  metrics_k: [5, 10]
  seed: 0
  device: cpu
  num_workers: 0
  threads: 1
log:
  tensorboard: false
  csv: true
  progress: false
