# The recipe of the shipped pretrained checkpoint (fim_predictor/assets/fim_highway.pt): the model of
# configs/highway.yaml trained on the first 1,200 training episodes of the highway-env accuracy benchmark's corpus
# (configs/bench_highway_3s.yaml: highway / merge / roundabout / intersection, mixed drivers, 2 s history + 3 s
# future at 10 Hz; its val and test splits have their own seed streams, so the test split stays held out).
#   .venv/bin/python benchmarks/accuracy_highway.py --future 3s --stage build --build-limit 1200 \
#       --out runs/bench_highway_3s_1200
#   .venv/bin/python -m fim_predictor.train --config configs/highway_pretrained.yaml --resume auto
# then the probabilities' temperature is fitted on the validation split and the weights (no optimiser state) are
# exported:
#   .venv/bin/fim calibrate --checkpoint runs/pretrained/best.pt --data runs/bench_highway_3s_1200/val \
#       --out runs/pretrained/calibrated.pt
#   .venv/bin/python -m fim_predictor.export runs/pretrained/calibrated.pt fim_predictor/assets/fim_highway.pt
# and scored on the benchmark's test split, group by group, beside the baselines:
#   .venv/bin/python benchmarks/accuracy_highway.py --future 3s --out runs/bench_highway_3s_1200 \
#       --stage checkpoint --checkpoint fim_predictor/assets/fim_highway.pt
# The shipped file was trained on the code of 12f932a; later code rounds differently (the selective scan's backward,
# the fused AdamW), so this recipe now trains another model of the same kind. Its metrics are in benchmarks/RESULTS.md ("The shipped checkpoint, retrained"): brier-minFDE_6 1.716 on the 5,591
# test windows against 2.278 for the 6-mode lane heuristic, ahead of it on every scenario type.
out: runs/pretrained
model:
  preset: highway          # 32 x 20 cells of 4 m, agent in row 4: 110 m ahead
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  decoder: {head: bimamba, mamba_layers: 2, mamba_state: 8, token_stride: 3, anchor: blend, grt_query: true,
            lane_anchor: true, lane_scores: true}
data:
  source: shards
  train: runs/bench_highway_3s_1200/train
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
  batch_size: 16
  eval_every: null          # validate at the end of each epoch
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
