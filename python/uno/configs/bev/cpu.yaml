# BEV semantic occupancy of the CPU study (docs/results/synthetic_cpu): the `cpu` model preset, whose region
# (x -16..32 m, y -24..24 m) holds a 32 m x 32 m square around the ego (the `small` evaluation grid), on the
# world models' 96 training logs (~4200 labelled windows: budgets 1, 10, 100, 1000 and all). Every run ends by
# early stopping on the validation logs (total_steps is a cap none reaches).
model:
  preset: cpu
data:
  dataset: synthetic
  batch_size: 2
  num_workers: 1
  options:
    preset: cpu
    logs: 96
    cache_dir: ~/.cache/uno/synthetic
optim:
  lr: 4.0e-4
  warmup_start_lr: 4.0e-5
  warmup_steps: 20
  total_steps: 4000
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/synthetic_cpu/runs
  seed: 0
  checkpoint_every: 50  # also the validation interval
  log_every: 10
  precision: auto
  compile: eager
bev:
  head: bev
  trainable: all
  classes: [vehicle]
  labels: 0
  region: 16.0
  horizon: 3.0
  queries: 4096
  psi_init: 1.0
  val_logs: 2
  val_windows: 16
  val_queries: 16384
  patience: 4
  eval_grid: small
  eval_logs: 4
