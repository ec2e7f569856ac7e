"""The benchmark scripts still run: each at a tiny size on the CPU, one after the other in one
subprocess (torch is imported once) on one thread (two busy-waiting OpenMP threads on a shared
2-core machine cost more CPU time than they save), each checking its op against its references
before it times and printing its table."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"

# script -> (arguments, text its output must contain)
OP_RUN = ["--device", "cpu", "--repeats", "1", "--markdown"]
RUNS = {
    "bench_voxelize.py": (OP_RUN + ["--scale", "0.002"],
                          "| voxelize_scatter float32->float32 fwd+bwd |"),
    "bench_sampler.py": (OP_RUN + ["--scale", "0.01"], "| sample_ray_queries unbalanced |"),
    "bench_gather.py": (OP_RUN + ["--scale", "0.001"], "| deformable_gather fwd+bwd | MSDA"),
    "bench_inference.py": (["--device", "cpu", "--preset", "small", "--extent", "6", "--modes", "bf16",
                            "--repeats", "1", "--warmup", "0"], "| bf16 |"),
    "bench_export.py": (OP_RUN + ["--scale", "0.01", "--small"], "| torch.export (.pt2) |"),
    "bench_loader.py": (["--preset", "small", "--duration", "5", "--windows", "2", "--repeats", "1"],
                        "| AV2 layout (feather files) |"),
    "gpu_train_step.py": (["--device", "cpu", "--preset", "small", "--steps", "1", "--warmup", "0",
                           "--n-pos", "500", "--n-neg", "500", "--kernels", "3"],
                          "| % of the step | operators dispatched |"),
}

# Runs each script as __main__ with its own argv and the bench folder importable, and marks where
# each one ends, so that a failure names its script.
RUNNER = """
import runpy, sys
bench, runs = sys.argv[1], sys.argv[2:]
sys.path.insert(0, bench)
for run in runs:
    script, *argv = run.split("\\x1f")
    sys.argv = [script] + argv
    print(f"=== {script}", flush=True)
    runpy.run_path(f"{bench}/{script}", run_name="__main__")
    print(f"=== {script} done", flush=True)
"""


@pytest.mark.slow  # about 14 s of CPU time in all
def test_bench_scripts_run_on_the_cpu():
    runs = ["\x1f".join([script] + args) for script, (args, _) in RUNS.items()]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # uno and uno_ext as installed (the source tree has no uno_ext._C)
    proc = subprocess.run([sys.executable, "-c", RUNNER, str(BENCH)] + runs, env=env,
                          capture_output=True, text=True, timeout=300)
    out = proc.stdout
    assert proc.returncode == 0, f"{out[-3000:]}\n{proc.stderr[-5000:]}"
    for script, (_, expected) in RUNS.items():
        assert f"=== {script} done" in out, script
        section = out.split(f"=== {script}\n")[1].split(f"=== {script} done")[0]
        assert expected in section, f"{script} printed:\n{section}"
