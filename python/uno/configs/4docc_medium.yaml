# The 4D-Occ-style baseline (uno.model.occ4d, preset paper: 140 m x 140 m x 9 m at 0.2 m, 5 history sweeps
# at 0.6 s, outputs every 0.6 s to 3 s) on the medium UnO's data and schedule (configs/medium.yaml), for the
# geometric 4D occupancy results beside the medium world models. Future sweeps every 0.6 s are the output
# times. The loss section is UnO's and unused here: the model renders depth (Occ4D.training_objective).
model:
  architecture: 4docc
  preset: paper
data:
  dataset: synthetic
  batch_size: 1
  num_workers: 4
  options:
    preset: paper
    logs: 6
    cache_dir: ~/.cache/uno/synthetic
    lidar: {columns: 900}
    window: {future_stride: 6}
optim:
  lr: 8.0e-4
  warmup_start_lr: 8.0e-5
  warmup_steps: 30
  total_steps: 1500
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/4docc_medium
  seed: 0
  checkpoint_every: 250
  log_every: 25
  precision: auto
  validation_windows: 8  # the held-out objective at every checkpoint (uno reproduce --preset medium)
  validation_logs: 2
