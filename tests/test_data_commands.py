"""The data tools (``tools/``): BEV pictures of sweeps and pseudo-labels, and scene statistics."""

import importlib.util
from pathlib import Path

import matplotlib.image as mpimg

from conftest import AV2_SAMPLE, needs_av2_sample

AV2 = str(AV2_SAMPLE)
TOOLS = Path(__file__).resolve().parents[1] / "tools"


def tool(name: str):
    """The script ``tools/<name>.py`` as a module (its ``main(argv)`` is the command line)."""
    spec = importlib.util.spec_from_file_location(f"tools_{name}", TOOLS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _png(path):
    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] > 400 and img.shape[1] > 400
    assert img[..., :3].std() > 0.05  # not a blank canvas


def test_bev_of_a_synthetic_sweep(tmp_path, capsys):
    tool("plot_sweep").main(["--out", str(tmp_path / "s.png"), "--seed", "2", "--sweep", "10"])
    _png(tmp_path / "s.png")
    assert "boxes" in capsys.readouterr().out


@needs_av2_sample
def test_bev_of_an_av2_sweep(tmp_path, capsys):
    tool("plot_sweep").main(["--out", str(tmp_path / "a.png"), "--dataset", "av2", "--root", AV2, "--sweep", "0"])
    _png(tmp_path / "a.png")
    assert "99229 points" in capsys.readouterr().out


@needs_av2_sample
def test_pseudo_label_picture_on_av2(tmp_path, capsys):
    tool("plot_pseudo_labels").main(["--root", AV2, "--out", str(tmp_path / "y.png"), "--n", "3000"])
    _png(tmp_path / "y.png")
    assert "3000 positives, 3000 negatives" in capsys.readouterr().out


def test_stats_prints_a_row_per_seed_and_the_mean(capsys):
    tool("scene_stats").main(["--seeds", "2", "--preset", "small", "--every", "4"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 4 and lines[-1].startswith("mean")
