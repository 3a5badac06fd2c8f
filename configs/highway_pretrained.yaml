# The recipe of the shipped pretrained checkpoint (fim_predictor/assets/fim_highway.pt): the quickstart model of
# configs/highway.yaml trained on a larger highway-env corpus (2,000 train / 200 val scenes, seed 100, 15 epochs).
#   .venv/bin/python -m fim_predictor.train --config configs/highway_pretrained.yaml --out runs/pretrained
# then the weights (no optimiser state) are exported with
#   .venv/bin/python -m fim_predictor.export runs/pretrained/best.pt fim_predictor/assets/fim_highway.pt
# Its metrics are in benchmarks/RESULTS.md. Everything else as in configs/highway.yaml:
out: runs/pretrained
model:
  # The model as it was when the shipped file was trained (before issue 13's fix; the checkpoint loads with these
  # values, see fim_predictor.checkpoint.LEGACY_VALUES). configs/highway.yaml holds the current quickstart model.
  preset: highway
  grid: {height: 32, width: 32, resolution: 2.0, plan_horizon: 30}   # the highway_2m grid
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0, input_scale: 1.0, kinematics: false}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  decoder: {head: bimamba, mamba_layers: 2, anchor: cv, query_inputs: false, relative_scores: false}
  loss: {cls_on: probabilities, cls_ce_weight: 0.0, proposal_weight: 0.0, refined_winner: proposal}
data:
  source: highway
  sample: {max_agents: 16, max_lanes: 48}
  highway:
    env_ids: [highway-v0, merge-v0, roundabout-v0, intersection-v0]
    train_scenes: 2000
    val_scenes: 200
    seed: 100
    episode_seconds: 8.0
    workers: 2
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-2
  schedule: cosine
  warmup_steps: 20
  min_lr_ratio: 0.05
  grad_clip: 5.0
train:
  epochs: 15
  batch_size: 16
  eval_every: null          # validate at the end of each epoch
  checkpoint_every: 200
  best_metric: brier-minFDE_6
  metrics_k: [6]
  seed: 0
  device: auto
  num_workers: 0
log:
  tensorboard: true
  csv: true
  progress: true
