# The small FiM of benchmarks/accuracy_nuscenes.py on real nuScenes windows (2 Hz: 4 past + current / 12 future
# keyframes, 25 x 25 grid of 2 m, K = 10 scored at K = 5 and 10). The architecture is that of the highway-env
# model shipped until 2026-12-21 (hidden 64, 2 context layers, Bi-Mamba x2, cv_anchor), so that a fine-tuning run
# could take every weight whose shape does not depend on the grid or the horizon from it; the figures in
# benchmarks/RESULTS.md were fine-tuned from that file (git show 5d8fcc8:fim_predictor/assets/fim_highway.pt). From
# the file shipped now a fine-tuning run takes 88.8 % of the values; those runs have not been made. The benchmark
# writes the train / evaluation shards (split by scene) and
# sets data.train, data.val, train.seed and, for fine-tuning, train.init_from; by hand:
#   python -m fim_predictor.data build --source scenarionet --targets all --out data/ns_train --input <train scenes>
#   python -m fim_predictor.data build --source scenarionet --targets all --out data/ns_eval --input <eval scenes>
#   python -m fim_predictor.train --config configs/bench_nuscenes.yaml --set data.train=data/ns_train \
#       data.val=data/ns_eval [--init-from fim_predictor/assets/fim_highway.pt]
# Validation runs only once, at the end (train.eval_every is larger than the run): the evaluation scenes are
# the benchmark's test set, so no checkpoint is picked on them; the benchmark scores last.pt.
out: runs/bench_nuscenes
model:
  preset: nuscenes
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
  epochs: 5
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
