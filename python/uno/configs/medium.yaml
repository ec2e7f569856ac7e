# The GPU results run of the point cloud forecasting benchmark (docs/results/synthetic_medium): the paper's
# region (x [-100, 150), y [-100, 100) m), F, layer counts, decoder and renderer at twice the paper's voxel
# (0.3125 m) and with two of the choices the paper leaves open smaller (uno.model.config: 7.8 M parameters),
# so that one GPU trains the four world models in a few device calls. Data: the paper's synthetic rig at half its
# columns (2 x 32 beams x 900 columns, ~52 k returns per sweep), six 20 s training logs, windows of 5
# history sweeps 0.6 s apart and future sweeps every 0.5 s up to the 3 s horizon (the synthetic horizons).
# Warm-up stays 2% of the run, as in the paper (1000 of 50 000 steps).
model:
  preset: medium
data:
  dataset: synthetic
  batch_size: 1
  num_workers: 6  # per process: run.sh trains two world models side by side on the 16-core GPU machine
  options:
    preset: paper
    logs: 6
    cache_dir: ~/.cache/uno/synthetic  # every sweep rendered once (run.sh's cache stage), read back by every run
    lidar: {columns: 900}
    window: {future_stride: 5}
loss:
  mode: balanced
  n_pos: 200000
  n_neg: 200000
  delta: 0.1
optim:
  lr: 8.0e-4
  warmup_start_lr: 8.0e-5
  warmup_steps: 30
  total_steps: 1500  # what two side-by-side runs reach in ~6 minutes of one GPU
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/medium
  seed: 0
  checkpoint_every: 250
  log_every: 25
  precision: auto
  validation_windows: 8  # the held-out objective at every checkpoint (uno reproduce --preset medium)
  validation_logs: 2
