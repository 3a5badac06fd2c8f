# FiM on nuScenes via ScenarioNet (2 Hz keyframes: 2 s history / 6 s future, 25 x 25 grid of 2 m, K = 10;
# the nuScenes leaderboard reports K = 5 and 10).
#
# Build the shards first (ScenarioNet-converted nuScenes *.pkl; every prediction target of each window):
#   python -m fim_predictor.data build --source scenarionet --input /data/nuscenes_sn/train --targets all \
#       --out data/nuscenes_train --workers 8
#   python -m fim_predictor.data build --source scenarionet --input /data/nuscenes_sn/val --targets all \
#       --out data/nuscenes_val --workers 8
# Train:  python -m fim_predictor.train --config configs/nuscenes.yaml --out runs/nuscenes
out: runs/nuscenes
model:
  preset: nuscenes
data:
  source: shards
  train: data/nuscenes_train
  val: data/nuscenes_val
optim:
  lr: 1.0e-3
  weight_decay: 1.0e-2
  schedule: cosine
  warmup_steps: 500
  grad_clip: 5.0
train:
  epochs: 40
  batch_size: 32
  checkpoint_every: 1000
  best_metric: brier-minFDE_10
  metrics_k: [5, 10]
  seed: 0
  device: auto
  num_workers: 4
log:
  tensorboard: true
  csv: true
  progress: true
