"""One table per kind of named thing (uno.registry, uno.loading.registries, uno.train.LOSS_MODES): lookups,
the configuration errors and the command line's choices read the same names, and the preset helper."""

import dataclasses

import pytest

from uno.cli import main
from uno.data.synthetic import SyntheticConfig
from uno.loading.build import build_dataset, build_model
from uno.loading.config import CHOICES, DataSection, ModelSection, load_config
from uno.loading.finetune_config import load_finetune_config
from uno.loading.registries import ARCHITECTURES, BEV_HEADS, DATASETS
from uno.model import ModelConfig, UnO
from uno.model.occ4d import Occ4D, Occ4DConfig
from uno.model.renderer import RendererConfig
from uno.registry import Registry, named_preset, replace_nested
from uno.train import LOSS_MODES


def test_a_registry_finds_its_entries_and_names_the_valid_ones():
    table = Registry("colour", {"red": 1})

    @table.register("blue")
    def blue():
        return 2

    assert table.get("red") == 1 and table["blue"] is blue and list(table) == ["red", "blue"] == table.names()
    with pytest.raises(ValueError, match=r"colour must be one of \['red', 'blue'\], got 'green'"):
        table.get("green")
    with pytest.raises(ValueError, match=r"config key 'paint' must be one of \['red', 'blue'\], got 'green'"):
        table.get("green", "config key 'paint'")
    with pytest.raises(ValueError, match="registered twice"):
        table.register("red")(blue)


def test_builders_dispatch_through_the_tables():
    assert type(build_model(ModelSection("uno", "small"))) is UnO
    occ = build_model(ModelSection("4docc", "small", {"history": 2}))
    assert type(occ) is Occ4D and occ.cfg.history == 2
    with pytest.raises(ValueError, match=r"'model.architecture' must be one of \['uno', '4docc'\]"):
        build_model(ModelSection("pointnet", "small"))
    with pytest.raises(ValueError, match=r"'data.dataset' must be one of \['synthetic', 'av2', 'kitti', 'nuscenes'\]"):
        build_dataset(DataSection(dataset="waymo"), 0)
    with pytest.raises(ValueError, match="'data.root' must name the kitti folder"):
        build_dataset(DataSection(dataset="kitti"), 0)


@pytest.mark.parametrize("key, table", [("model.architecture", ARCHITECTURES), ("data.dataset", DATASETS),
                                        ("loss.mode", LOSS_MODES)])
def test_config_errors_list_the_tables_names(key, table):
    assert tuple(CHOICES[tuple(key.split("."))]) == tuple(table.names())
    with pytest.raises(ValueError, match=f"'{key}' must be one of .*{table.names()[-1]}"):
        load_config("small", [f"{key}=nonesuch"])


def test_bev_heads_in_the_config_and_on_the_command_line(capsys):
    assert BEV_HEADS.names() == ["bev", "implicito", "mp3"]
    with pytest.raises(ValueError, match=r"'bev.head' must be one of \('bev', 'implicito', 'mp3'\)"):
        load_finetune_config("small", ["bev.head=unet"])
    with pytest.raises(SystemExit, match="2"):
        main(["finetune", "--labels", "1", "--out", "x", "--head", "unet"])
    err = capsys.readouterr().err
    assert "invalid choice: 'unet'" in err and all(name in err.split("choose from")[1] for name in BEV_HEADS)


@pytest.mark.parametrize("owner, preset", [("ModelConfig.preset", ModelConfig.preset),
                                           ("Occ4DConfig.preset", Occ4DConfig.preset),
                                           ("RendererConfig.preset", RendererConfig.preset),
                                           ("SyntheticConfig.preset", SyntheticConfig.preset)])
def test_every_preset_goes_through_one_helper(owner, preset):
    assert preset("small") == preset("small") and preset("small") is not preset("small")
    with pytest.raises(ValueError, match=rf"{owner}: argument 'name' must be one of \[.*'small'.*\], got 'huge'"):
        preset("huge")


def test_named_preset_and_replace_nested():
    @dataclasses.dataclass(frozen=True)
    class Inner:
        a: int = 1

    @dataclasses.dataclass(frozen=True)
    class Outer:
        inner: Inner = Inner()
        b: float = 0.5

    table = {"x": Outer()}
    assert named_preset(table, "x", "Outer.preset", b=2.0) == Outer(Inner(1), 2.0)
    assert replace_nested(Outer(), {"inner": {"a": 3}}) == Outer(Inner(3), 0.5)
    with pytest.raises(ValueError, match="Inner has no field 'c'"):
        replace_nested(Outer(), {"inner": {"c": 3}})
