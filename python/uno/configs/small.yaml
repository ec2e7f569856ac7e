# The CPU preset trained by `uno demo`: the same model code and schedule with smaller numbers.
# Warm-up stays 2% of the run, as in the paper (1000 of 50 000 steps).
model:
  preset: small
data:
  dataset: synthetic
  batch_size: 2
  num_workers: 0
  options:  # the small synthetic rig and logs, with the paper's 3 s horizon (future sweeps every 0.5 s)
    preset: small
    logs: 2
    window: {history: 3, interval_s: 0.3, horizon_s: 3.0, future_stride: 5}
loss:
  mode: balanced
  n_pos: 4096
  n_neg: 4096
  delta: 0.1
optim:
  lr: 8.0e-4
  warmup_start_lr: 8.0e-5
  warmup_steps: 12
  total_steps: 600
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/small
  seed: 0
  checkpoint_every: 100
  log_every: 10
  precision: auto
