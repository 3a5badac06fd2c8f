# FiM on highway-env scenes (10 Hz, 2 s history / 3 s future, 32 x 20 grid of 4 m, K = 6).
#
# Data: generated on the fly from highway-env with data.highway.seed; built once (resumable) into
# <out>/data/{train,val} with the dataset builder and reused by later runs and by --resume. Validation scenes
# use their own seed stream, so they are held out. To train on prebuilt shards instead:
#   python -m fim_predictor.data build --source highway --episodes 50 --out data/highway_train --seed 0
#   python -m fim_predictor.data build --source highway --episodes 10 --out data/highway_val --seed 1
#   python -m fim_predictor.train --config configs/highway.yaml \
#       --set data.source=shards data.train=data/highway_train data.val=data/highway_val
#
# Train:   python -m fim_predictor.train --config configs/highway.yaml --out runs/highway
# Resume:  python -m fim_predictor.train --config configs/highway.yaml --out runs/highway --resume auto
# DDP:     torchrun --nproc_per_node 2 -m fim_predictor.train --config configs/highway.yaml --out runs/highway
# A small model for 2 CPU cores (hidden 64, fewer rollouts, Bi-Mamba x2); drop the model overrides for the paper's
# full size (hidden 128, Bi-Mamba x4).
# Quickstart budget: as written (600 / 100 scenes, 15 epochs = 570 steps of 16 samples) it trained in 174 s on the
# 2-core AMD EPYC with nothing else running (2026-12-21; 692 s with the cores shared), plus generating the scenes; its
# figures are in README.md and benchmarks/RESULTS.md (summary.json's "cv/" keys: constant
# velocity on the same val scenes). 600 scenes for 15 epochs beat 300 for 30 at the same number of steps
# (benchmarks/RESULTS.md, "The forecasting fix").
out: runs/highway
model:
  preset: highway          # 32 x 20 cells of 4 m, agent in row 4: 110 m ahead (fim_predictor/data/presets.py)
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  # token_stride 3: the refinement and the Bi-Mamba run over 10 tokens of 3 steps each instead of 30 (most of a CPU
  # step's cost; benchmarks/train_speed.py); mamba_state 8 halves the scan's state. Proposals are residuals of a
  # learned mix of the constant-velocity extrapolation and their own GRT driven at the current speed (anchor: blend;
  # with the default cv anchor the modes of some seeds sat on one line for 5 epochs), and each query embeds its GRT's
  # path (grt_query). The constant-velocity part of that mix follows the target's lane, each proposal on the lane
  # branch nearest its GRT (lane_anchor; a straight line where no lane matches). Each mode's logit adds a learned term
  # of where it ends relative to the lane paths (lane_scores: the mode nearest the lane-following path wins most
  # often). Drop these for the paper's full size. `fim quickstart` then fits the probabilities' temperature on the
  # validation scenes (fim calibrate, decoder.score_temperature).
  decoder: {head: bimamba, mamba_layers: 2, mamba_state: 8, token_stride: 3, anchor: blend, grt_query: true,
            lane_anchor: true, lane_scores: true}
data:
  source: highway
  sample: {max_agents: 16, max_lanes: 48}
  highway:
    env_ids: [highway-v0, merge-v0, roundabout-v0, intersection-v0]
    train_scenes: 600
    val_scenes: 100
    seed: 0
    episode_seconds: 8.0
    workers: 2
optim:
  lr: 3.0e-3
  weight_decay: 1.0e-2
  schedule: cosine
  warmup_steps: 20
  min_lr_ratio: 0.05
  grad_clip: 5.0
  ema_decay: 0.98           # validate, keep and ship the moving average of the weights (about 50 steps)
train:
  epochs: 15
  batch_size: 16
  eval_every: null          # validate at the end of each epoch
  checkpoint_every: 50
  best_metric: brier-minFDE_6
  metrics_k: [6]
  seed: 0
  device: auto
  num_workers: 0
log:
  tensorboard: true
  csv: true
  progress: true
