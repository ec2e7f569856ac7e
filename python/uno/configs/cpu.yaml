# The CPU study (docs/results/synthetic_cpu, `uno reproduce`): the `cpu` presets of the model and of the
# synthetic world (uno.model.config, uno.data.synthetic.config): the small architecture over a 48 m x 48 m ROI
# at 0.75 m, a rig seeing 14 m from an ego at 2-4 m/s (every scored ray inside the ROI), the paper's 3 s horizon
# with future sweeps every 0.5 s, 96 logs of 8 s (on 32 logs the held-out objective rose after ~3000 steps of
# batch 2). The study records the held-out objective (run.validation_windows) at every checkpoint and whether
# it changed by less than 3% over the last doubling of the steps.
model:
  preset: cpu
data:
  dataset: synthetic
  batch_size: 2
  num_workers: 1  # window loading overlaps the model's step
  options:
    preset: cpu
    logs: 96
    cache_dir: ~/.cache/uno/synthetic
loss:
  mode: balanced
  n_pos: 2048
  n_neg: 2048
  delta: 0.1
optim:
  lr: 8.0e-4
  warmup_start_lr: 8.0e-5
  warmup_steps: 96  # 2% of the run, as in the paper (1000 of 50 000 steps)
  total_steps: 4800
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/synthetic_cpu/pretrain/uno
  seed: 0
  checkpoint_every: 150
  log_every: 20
  precision: auto
  validation_windows: 16
  validation_logs: 2
  held_out_logs: 8  # the evaluations' split: the 16 non-overlapping windows of 8 logs no run trains or tunes on
