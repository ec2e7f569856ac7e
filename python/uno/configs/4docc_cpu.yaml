# The 4D-Occ-style baseline (uno.model.occ4d) of the CPU study: the `cpu` UnO's data and schedule (configs/cpu.yaml),
# with future sweeps every 0.6 s (the model's output times and the geometric eval's times).
# The loss section is UnO's and unused here: the model renders depth (Occ4D.training_objective).
model:
  architecture: 4docc
  preset: cpu
data:
  dataset: synthetic
  batch_size: 2
  num_workers: 1
  options:
    preset: cpu
    logs: 96
    cache_dir: ~/.cache/uno/synthetic
    window: {future_stride: 6}
optim:
  lr: 8.0e-4
  warmup_start_lr: 8.0e-5
  warmup_steps: 96
  total_steps: 4800
  weight_decay: 1.0e-4
  grad_clip: 1.0
run:
  out_dir: runs/synthetic_cpu/pretrain/4docc
  seed: 0
  checkpoint_every: 150
  log_every: 20
  precision: auto
  validation_windows: 16
  validation_logs: 2
  held_out_logs: 8  # the evaluations' split: the 16 non-overlapping windows of 8 logs no run trains or tunes on
