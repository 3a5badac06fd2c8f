# The nuScenes FiM (issue 30): configs/real.yaml's recipe on the 2 Hz nuScenes windows (4 past keyframes + the
# current one, 12 future = 6 s, K = 10), fine-tuned from fim_predictor/assets/fim_highway.pt.
#
# Selection and ship rule (written 2026-12-24 19:14 UTC, before any run of this recipe, real or quick):
# - data: the ScenarioNet nuScenes v1.0-mini scenes of the shared data, split by scene: scene-0061, scene-0553 and
#   scene-1077 train, scene-1100 validates, scene-0796 and scene-1094 evaluate (benchmarks/accuracy_nuscenes.py's
#   evaluation scenes, so the figures compare); every vehicle observed at the current and every future step of a
#   window is a target;
# - runs: from scratch (optim.lr=3e-3, no init_from) and fine-tuned (this file), seeds 0, 1, 2;
# - checkpoint: each run's best.pt, the weight average (EMA 0.9) with the lowest brier-minFDE_10 on the validation
#   scene, validated every epoch; a run stops after 3 validations without a new best or after 20 epochs;
# - run: the one whose best.pt has the lowest of that validation figure (ties: fine-tuned, then the lower seed:
#   benchmarks/real_pooled.py's choose_run);
# - ship: only if that figure is lower than lane constant velocity with 10 modes (lane-CV-10) scores on the same
#   validation scene (brier-minFDE_10). Then its probabilities' temperature is fitted on the validation scene (fim
#   calibrate) and the file exported as fim_predictor/assets/fim_nuscenes.pt; otherwise nothing is exported.
# The evaluation scenes are read for reporting only, never for choosing.
#
# Second recipe (written 2026-12-25 01:25 UTC, before any of its runs): the fine-tuned runs with
# optim.new_param_lr_scale=10 (configs/real.yaml's fourth recipe: the tensors init_from leaves at initialisation, here
# the proposal head and the step embeddings, train at 10x the rate), seeds 0, 1, 2, into runs/bench_real_nuscenes_lrscale:
#   .venv/bin/python -m benchmarks.real_nuscenes --variants finetune --out runs/bench_real_nuscenes_lrscale \
#       --set optim.new_param_lr_scale=10 --ship --ship-to runs/bench_real_nuscenes_lrscale/fim_nuscenes.pt
# Its chosen run replaces the shipped fim_nuscenes.pt only if it validates lower than the shipped file's run did
# (scratch seed 1, brier-minFDE_10 2.684 on the validation scene); then this file gets the option.
#
# benchmarks/real_nuscenes.py builds the shards, fills data.train / data.val / train.seed and runs it:
#   .venv/bin/python -m benchmarks.real_nuscenes                  # scratch and fine-tuned, 3 seeds, scored
#   .venv/bin/python -m benchmarks.real_nuscenes --ship           # and apply the ship rule above
#
# Model: configs/real.yaml's (the shipped highway-env architecture, with its decoder switches) on the nuScenes
# preset's horizons and configs/bench_real_nuscenes.yaml's grid, the highway preset's: 32 x 20 cells of 4 m, agent in
# row 4, 110 m ahead, planning horizon 28 (the nuScenes preset's 25 x 25 cells of 2 m leave a third of the 6 s
# endpoints off the grid). train.init_from copies every tensor of the 10 Hz file whose name and shape match (99.5 %
# of the values); the proposal head and the step embeddings (other horizon) and the fixed mode's motion term (not
# in that file) start at initialisation, see each run's init_from.json.
# No history truncation (configs/real.yaml cuts 10 Hz histories of other lengths): every nuScenes window has its
# full 2 s of history.
out: runs/real_nuscenes
model:
  preset: nuscenes         # 2 Hz: 5 history / 12 future steps
  grid: {height: 32, width: 20, resolution: 4.0, agent_cell: [4, 10], plan_horizon: 28}
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  decoder: {num_modes: 10, head: bimamba, mamba_layers: 2, mamba_state: 8, token_stride: 3, anchor: blend,
            grt_query: true, lane_anchor: true, lane_scores: true, member_weights: true, fixed_mode: lane,
            fixed_mode_motion: true}
data:
  source: shards
  train: null
  val: null
  sample: {max_agents: 16, max_lanes: 48}
optim:
  lr: 5.0e-4
  weight_decay: 1.0e-2
  schedule: cosine
  warmup_steps: 10
  min_lr_ratio: 0.05
  grad_clip: 5.0
  ema_decay: 0.9
train:
  epochs: 20               # at most: train.patience ends a run earlier
  patience: 3
  eval_every: null         # validate at the end of every epoch
  batch_size: 16
  checkpoint_every: 100
  best_metric: brier-minFDE_10
  metrics_k: [5, 10]
  seed: 0
  device: auto
  threads: 1
  num_workers: 0
  init_from: highway
log:
  tensorboard: false
  csv: true
  progress: false
