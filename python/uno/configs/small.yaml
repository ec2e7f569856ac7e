# The CPU preset (`uno demo` trains it, for fewer steps): the same model code and schedule with smaller numbers.
# Warm-up stays 2% of the run, as in the paper (1000 of 50 000 steps).
model:
  preset: small
data:
  dataset: synthetic
  batch_size: 2
  num_workers: 1  # window rendering overlaps the model's step
  options:  # the small synthetic rig and logs, with the paper's 3 s horizon (future sweeps every 0.5 s)
    preset: small
    logs: 8  # 352 windows: with 2 logs (88) the model learned those streets, not traffic
    window: {history: 3, interval_s: 0.3, horizon_s: 3.0, future_stride: 5}
    cache_dir: ~/.cache/uno/synthetic  # sweeps rendered once, read back by every run and worker
loss:
  mode: balanced
  n_pos: 8192
  n_neg: 8192
  delta: 0.1
optim:
  lr: 8.0e-4
  warmup_start_lr: 8.0e-5
  warmup_steps: 22
  total_steps: 1100  # ~8 min on 2 idle CPU cores (`uno demo` trains 300 of its own: uno.jobs.demo.DEMO_STEPS)
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/small
  seed: 0
  checkpoint_every: 100
  log_every: 10
  precision: auto
