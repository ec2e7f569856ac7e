# BEV semantic occupancy on the `medium` model preset (the benchmark's GPU results preset: the paper's region at a
# 0.3125 m voxel, configs/medium.yaml), the paper's protocol (§4.2): queries uniform in the 80 m x 80 m region
# around the ego and t in [0, 3] s, one "vehicle" class, early stopping on a labelled validation split; the
# main evaluation grid (0.4 m, 80 m x 80 m, t = 0, 0.5, ..., 3 s). The data are medium.yaml's (the paper rig at
# half its columns, the same sweep cache) on eight logs, ~1170 labelled windows: budgets 1, 10, 100, 1000, all.
# The schedule is shorter than paper.yaml's (validation every 100 steps, patience 3, at most 1500 steps) so
# that the 24 runs of `uno bev-study` fit a few GPU calls.
model:
  preset: medium
data:
  dataset: synthetic
  batch_size: 1
  num_workers: 4
  options:
    preset: paper
    logs: 8
    cache_dir: ~/.cache/uno/synthetic
    lidar: {columns: 900}
    window: {future_stride: 5}
optim:
  lr: 4.0e-4
  warmup_start_lr: 4.0e-5
  warmup_steps: 30
  total_steps: 1500  # a cap: early stopping usually ends the run before
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/bev_medium
  seed: 0
  checkpoint_every: 100  # also the validation interval
  log_every: 25
  precision: auto
  compile: eager  # short runs: compiling each budget's model would cost more than it saves
bev:
  head: bev
  trainable: all
  classes: [vehicle]
  labels: 0
  region: 40.0
  horizon: 3.0
  queries: 100000
  psi_init: 1.0
  val_logs: 2
  val_windows: 16
  val_queries: 65536
  patience: 3
  eval_grid: main
