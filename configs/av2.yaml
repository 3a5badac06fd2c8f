# FiM on Argoverse 2 motion forecasting (10 Hz, 5 s history / 6 s future, 48 x 32 grid of 2 m, K = 6).
#
# Build the shards first (once; resumable; AV2 scenario folders hold scenario_<id>.parquet + the map JSON):
#   python -m fim_predictor.data build --source av2 --input /data/av2/train --out data/av2_train --workers 8
#   python -m fim_predictor.data build --source av2 --input /data/av2/val --out data/av2_val --workers 8
# Train:  python -m fim_predictor.train --config configs/av2.yaml --out runs/av2
# DDP:    torchrun --nproc_per_node 4 -m fim_predictor.train --config configs/av2.yaml --out runs/av2
# Each rank reads its own part of the shards; batch_size is per rank.
out: runs/av2
model:
  preset: av2
data:
  source: shards
  train: data/av2_train
  val: data/av2_val
  cache_shards: 64
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-2
  schedule: piecewise       # SIMPL: warm up over 1 epoch, hold, decay linearly at the end
  piecewise_epochs: [0.0, 1.0, 40.0, 50.0]
  piecewise_factors: [0.1, 1.0, 1.0, 0.1]
  grad_clip: 5.0
train:
  epochs: 50
  batch_size: 32
  checkpoint_every: 1000
  best_metric: brier-minFDE_6
  metrics_k: [1, 6]
  seed: 0
  device: auto
  num_workers: 4
log:
  tensorboard: true
  csv: true
  progress: true
