# The real-data FiM (issue 30): the shipped highway-env model's architecture (configs/highway_broad.yaml), fine-tuned
# from fim_predictor/assets/fim_highway.pt on the pooled real 10 Hz datasets of the shared data (Waymo Open Motion
# TFRecord + ScenarioNet, INTERACTION, CommonRoad/NGSIM, Argoverse 2), each cut at its own history (Waymo 1.1 s,
# INTERACTION and NGSIM 1 s, AV2 the model's 2 s of its 5 s) and padded to the model's 2 s, with 3 s of future.
# Training cuts half the histories to a random 0.5-2 s (data.history_truncation), validates every epoch on the pooled
# validation split (by time or by scene, never by window of one track) and stops after 3 validations without a
# new best (train.patience); best.pt is kept, calibrated on the same split and shipped as fim_real.pt.
# benchmarks/real_pooled.py builds the shards, fills data.train / data.val / train.seed and runs it:
#   .venv/bin/python benchmarks/real_pooled.py                   # scratch and fine-tuned, 3 seeds, scored
#   .venv/bin/python benchmarks/real_pooled.py --ship            # and export the seed chosen on validation
# By hand, on shards of one's own:
#   python -m fim_predictor.train --config configs/real.yaml --set data.train=TRAIN data.val=VAL
#
# decoder.fixed_mode_motion (added 2026-12-24 19:04 UTC, written here before any score of it was read): the fixed
# lane candidate's logit adds a learned term of the target's observed motion, so that a parked target can put its
# probability on the exact extrapolation. Rule: this recipe replaces the one without it (its six runs of
# 2026-12-24 16:06 UTC, best pooled validation brier-minFDE_6 1.643, fine-tuned seed 1) only if one of its runs
# validates lower than 1.643 on the same pooled validation split; the file shipped is then choose_run's pick among
# its runs (benchmarks/real_pooled.py), calibrated on that split as before. Otherwise the term is switched off again
# and fim_real.pt stays as it is.
# Result (19:33 UTC): fine-tuned seed 1 validated at 1.623, so the term stays and that run shipped.
#
# decoder.lane_lateral_rate: 0.5 (added 2026-12-24 19:38 UTC, written here before any score of it was read): the
# lane-following paths (the lane anchor, the fixed lane mode, the lane scores) close on the lane centre by at most
# 0.5 m per metre driven, so a stopped target stays where it stands instead of sliding onto its lane's centre over
# 2 s (on the pooled validation split the fixed lane mode ended 0.43 m from the truth of the targets that move less
# than 1 m, constant velocity 0.13 m). Rule: this recipe replaces the one without it (best pooled validation 1.623)
# only if one of its runs validates lower than 1.623 on the same split; then choose_run picks among its runs and the
# pick is calibrated and shipped as before. Otherwise the rate is removed again and fim_real.pt stays.
# Result (20:27 UTC): fine-tuned seed 1 validated at 1.527, so the rate stays and that run shipped.
#
# optim.new_param_lr_scale: 10 (added 2026-12-24 22:27 UTC, written here before any score of it was read): the one
# part a warm start from the highway file leaves at initialisation, the fixed mode's motion term (zero at the start),
# trains at 10x the fine-tuning rate. Why: on the pooled validation split the shipped file gives the fixed lane mode
# 0.34 of the probability, on average, for the 40 Waymo targets that stand still (under 0.05 m/s) and stay so, though
# that mode ends 0.09 m from their truth; the brier penalty (1 - p)^2 is most of their error. Only fine-tuned runs
# change (a run from scratch has no warm start). Rule: this recipe replaces the one without it (best pooled validation
# 1.527) only if one of its fine-tuned runs validates lower than 1.527 on the same split; then choose_run picks among
# its runs and the pick is calibrated and shipped as before. Otherwise the scale is removed again and fim_real.pt stays.
# Result (22:44 UTC): the fine-tuned seeds validated at 1.532 / 1.478 / 1.450, so the scale stays and seed 2 shipped.
#
# An experiment, not a recipe (written 2026-12-25 01:57 UTC, before its runs): the same fine-tuning from a better
# highway-env starting point, the broad recipe's 456k continuation (runs/broad_10x_s0/calibrated.pt, highway val
# 1.157 against 1.289 for the shipped highway file, which failed the closed-loop gate and is not in the repository):
#   .venv/bin/python benchmarks/real_pooled.py --variants finetune --out runs/bench_real_init456k \
#       --init-from runs/broad_10x_s0/calibrated.pt
# It ships nothing (its starting file cannot be rebuilt from a fresh clone without that run). It asks whether a
# better highway file makes a better real one: if its seeds validate lower than this recipe's (1.532 / 1.478 /
# 1.450), the real file is fine-tuned again once a better highway file ships (train.init_from: highway).
# Result (02:17 UTC): validation 1.506 / 1.413 / 1.404, lower on every seed; the evaluation windows (read for the
# report) do not follow (pooled 1.435 +- 0.020 at T = 1 against 1.425 +- 0.007). benchmarks/RESULTS.md, real data.
#
# Training windows every 0.2 s (benchmarks/real_pooled.py --train-stride 0.2; added 2026-12-25 06:49 UTC, written here
# before any score of it was read): every dataset's training part is cut into windows 0.2 s apart instead of its own
# stride (0.5 s; INTERACTION 1 s), so each recorded second gives the same number of windows in every dataset and the
# 625 training samples become about 2,700 (Waymo ~125, INTERACTION ~2,400, NGSIM ~140, AV2 ~70). Validation and
# evaluation windows are the same ones as before (checked: the same window keys). Rule: this replaces the fourth
# recipe (best pooled validation 1.450) only if one of its fine-tuned runs validates lower than 1.450 on the same
# split; then choose_run picks among its runs, and the pick is calibrated and shipped as before. Otherwise the
# stride stays the datasets' own and fim_real.pt stays. Command:
#   .venv/bin/python benchmarks/real_pooled.py --variants finetune --train-stride 0.2 --out runs/bench_real_stride02 \
#       --ship --ship-to runs/bench_real_stride02/fim_real.pt
# Result (07:24 UTC): the fine-tuned seeds validated at 1.433 / 1.440 / 1.358, so the stride stays (the script's
# default since) and seed 2 shipped (T 0.216).
out: runs/real
model:
  preset: highway          # 32 x 20 cells of 4 m, agent in row 4: 110 m ahead
  hidden_size: 64
  encoder: {context_layers: 2, dropout: 0.0}
  qirl: {num_rollouts_train: 32, num_rollouts_eval: 64}
  ogm: {base_channels: 16}
  decoder: {head: bimamba, mamba_layers: 2, mamba_state: 8, token_stride: 3, anchor: blend, grt_query: true,
            lane_anchor: true, lane_scores: true, member_weights: true, fixed_mode: lane,
            fixed_mode_motion: true, lane_lateral_rate: 0.5}
data:
  source: shards
  train: null
  val: null
  sample: {max_agents: 16, max_lanes: 48}
  history_truncation: 0.5
  min_history: 5
optim:
  lr: 5.0e-4
  weight_decay: 1.0e-2
  schedule: cosine
  warmup_steps: 10
  min_lr_ratio: 0.05
  grad_clip: 5.0
  ema_decay: 0.9
  new_param_lr_scale: 10.0
train:
  epochs: 12
  patience: 3
  batch_size: 16
  checkpoint_every: 100
  best_metric: brier-minFDE_6
  metrics_k: [6]
  seed: 0
  device: auto
  threads: 1
  num_workers: 0
  init_from: highway
log:
  tensorboard: false
  csv: true
  progress: false
