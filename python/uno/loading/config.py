"""Training configuration: dataclasses loaded from YAML, with ``section.key=value`` overrides.

A config is named (``paper``, ``small``: the files shipped in ``uno/configs/``) or given as a path to a
YAML file. Overrides are applied to the YAML mapping before it becomes dataclasses, so an override
of a misspelled key fails the same way as a misspelled key in the file.
"""

import dataclasses
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Iterable, Union

import yaml

from uno.loading.registries import ARCHITECTURES, DATASETS
from uno.model.renderer import RAY_OBJECTIVES
from uno_ext.sampler import MODES as SAMPLING_MODES


@dataclass
class ModelSection:
    """Which model to build: ``architecture`` ``uno`` (a ``uno.model.ModelConfig`` preset) or
    ``4docc`` (a ``uno.model.occ4d.Occ4DConfig`` preset), and fields of the preset to replace."""

    architecture: str = "uno"
    preset: str = "paper"
    overrides: dict = field(default_factory=dict)


@dataclass
class DataSection:
    """The dataset of windows and how each process loads it."""

    dataset: str = "synthetic"  # synthetic | av2 | kitti | nuscenes
    root: str = ""  # folder of a real dataset; unused for the synthetic world
    options: dict = field(default_factory=dict)  # fields of the dataset's config
    batch_size: int = 1  # windows per process and step
    num_workers: int = 0


@dataclass
class LossSection:
    """Pseudo-label sampling and the BCE objective (paper: balanced, N+ = N- = 900 000)."""

    # balanced: N+ on R+ and N- on R-; unbalanced: N+ + N- uniform on rays; depth_rendering /
    # free_space_rendering: the ray-objective baselines (uno.train.ray_batch; n_pos, n_neg, delta unused)
    mode: str = "balanced"
    n_pos: int = 900_000
    n_neg: int = 900_000
    delta: float = 0.1  # length of the positive segment behind each return, metres


@dataclass
class OptimSection:
    """AdamW with linear warm-up then cosine decay to zero at ``total_steps`` (paper values)."""

    lr: float = 8e-4
    warmup_start_lr: float = 8e-5
    warmup_steps: int = 1000
    total_steps: int = 50_000
    weight_decay: float = 1e-4
    betas: list = field(default_factory=lambda: [0.9, 0.999])
    grad_clip: float = 1.0  # max global gradient norm; the paper does not state one; 0 disables
    accumulation: int = 1  # micro-batches of data.batch_size windows per process and update
    # A step whose loss or gradient norm is NaN or infinite: "stop" ends the run naming the step and
    # its windows, "skip" drops its update (counted, warned, logged as train/skipped_steps). Either
    # way no checkpoint holds non-finite weights (uno.train.nonfinite).
    nonfinite: str = "stop"

    def __post_init__(self):  # checked when the config is read, before any data is built
        if not 0 <= self.warmup_steps < self.total_steps:
            raise ValueError(f"optim.warmup_steps must be in [0, optim.total_steps), got "
                             f"{self.warmup_steps} and {self.total_steps}")


@dataclass
class RunSection:
    """Where outputs go, how often they are written, seeding and numerics."""

    out_dir: str = "runs/train"
    seed: int = 0
    checkpoint_every: int = 1000  # steps; a checkpoint is also written after the last step
    log_every: int = 50  # steps between TensorBoard scalars
    precision: str = "auto"  # auto (bf16 autocast on CUDA, fp32 on CPU) | bf16 | fp32
    device: str = "auto"  # auto | cpu | cuda
    progress: bool = True  # tqdm bar on rank 0
    # The network: eager (default) | compiled (torch.compile) | auto (compiled on CUDA). Compiled UnO
    # trains (the native ops take inductor's layouts of saved tensors, strided or not); eager stays the
    # default until a GPU timing shows compile pays for its build time.
    compile: str = "eager"
    profile_steps: list = field(default_factory=list)  # [first, stop): torch.profiler -> profile.txt
    # The held-out objective (uno.train.held_out): 0 = off; else this many windows, scored at every checkpoint
    validation_windows: int = 0
    validation_logs: int = 2  # synthetic logs it spreads over (seeds uno.train.held_out.VALIDATION_SEED_OFFSET+)
    validation_root: str = ""  # real data: the folder of the validation split
    # Synthetic logs the evaluations score (seeds uno.jobs.common.held_out_seed+); 0 = as many as the training data's
    held_out_logs: int = 0


@dataclass
class TrainConfig:
    """A training run's whole configuration, one dataclass per YAML section."""

    model: ModelSection = field(default_factory=ModelSection)
    data: DataSection = field(default_factory=DataSection)
    loss: LossSection = field(default_factory=LossSection)
    optim: OptimSection = field(default_factory=OptimSection)
    run: RunSection = field(default_factory=RunSection)

    def to_dict(self) -> dict:
        """The config as nested plain dicts (as the YAML reads)."""
        return dataclasses.asdict(self)


CHOICES = {
    ("model", "architecture"): tuple(ARCHITECTURES),
    ("loss", "mode"): SAMPLING_MODES + RAY_OBJECTIVES,  # the keys of uno.train.objectives.LOSS_MODES
    ("optim", "nonfinite"): ("stop", "skip"),
    ("run", "precision"): ("auto", "bf16", "fp32"),
    ("run", "device"): ("auto", "cpu", "cuda"),
    ("run", "compile"): ("auto", "compiled", "eager"),
    ("data", "dataset"): tuple(DATASETS),
}
AT_LEAST_ONE = {("data", "batch_size"), ("optim", "accumulation"), ("optim", "total_steps"), ("run", "validation_logs")}


def preset_names() -> list:
    """Names of the configs shipped with the package."""
    return sorted(p.name[:-5] for p in resources.files("uno.configs").iterdir()
                  if p.name.endswith(".yaml"))


def load_config(name_or_path: Union[str, Path], overrides: Iterable[str] = ()) -> TrainConfig:
    """Reads a shipped config by name (``"small"``) or a YAML file by path, then applies overrides.

    Each override is ``section.key=value`` (``optim.lr=1e-3``, ``model.overrides.feature_dim=32``);
    the value is parsed as YAML, so ``true``, ``3``, ``[1, 2]`` have their usual types.
    """
    text = _read_config_text(str(name_or_path))
    try:
        tree = yaml.safe_load(text) or {}
    except yaml.YAMLError as e:
        raise ValueError(f"config '{name_or_path}' is not valid YAML: {e}") from e
    if not isinstance(tree, dict):
        raise ValueError(f"config '{name_or_path}' must be a mapping of sections, got {type(tree).__name__}")
    for item in overrides:
        apply_override(tree, item)
    return from_dict(TrainConfig, tree, "")


def _read_config_text(name_or_path: str) -> str:
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml") or path.exists():
        if not path.is_file():
            raise FileNotFoundError(f"config file '{path}' does not exist")
        return path.read_text()
    shipped = resources.files("uno.configs") / f"{name_or_path}.yaml"
    if not shipped.is_file():
        raise ValueError(f"unknown config '{name_or_path}': give a YAML path or one of {preset_names()}")
    return shipped.read_text()


def apply_override(tree: dict, item: str) -> None:
    """Sets ``tree[a][b]... = value`` from ``"a.b...=value"``, creating nested mappings as needed."""
    key, sep, raw = item.partition("=")
    if not sep or not key or any(not part for part in key.split(".")):
        raise ValueError(f"override '{item}' must look like 'section.key=value'")
    *parents, leaf = key.split(".")
    node = tree
    for part in parents:
        child = node.setdefault(part, {})
        if not isinstance(child, dict):
            raise ValueError(f"override '{item}': '{part}' is a value, not a section")
        node = child
    node[leaf] = yaml.safe_load(raw)


def from_dict(cls, tree: dict, where: str):
    """Builds dataclass ``cls`` from a mapping, rejecting unknown keys and values of the wrong type."""
    if not isinstance(tree, dict):
        raise ValueError(f"config section '{where or '<root>'}' must be a mapping, got {tree!r}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(tree) - names)
    if unknown:
        raise ValueError(f"config section '{where or '<root>'}' has unknown keys {unknown}; "
                         f"known: {sorted(names)}")
    values = {}
    for name, value in tree.items():
        path = f"{where}.{name}" if where else name
        kind = hints[name]
        if dataclasses.is_dataclass(kind):
            values[name] = from_dict(kind, value, path)
        else:
            values[name] = _coerce(value, kind, path)
            choices = CHOICES.get(tuple(path.split(".")))
            if choices and values[name] not in choices:
                raise ValueError(f"config key '{path}' must be one of {choices}, got {value!r}")
            if tuple(path.split(".")) in AT_LEAST_ONE and values[name] < 1:
                raise ValueError(f"config key '{path}' must be >= 1, got {value!r}")
    return cls(**values)


def _coerce(value, kind, path: str):
    if kind is float and isinstance(value, str):
        try:  # PyYAML reads '1e-4' (no dot) as a string
            return float(value)
        except ValueError:
            pass
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if not isinstance(value, kind) or kind in (int, float) and isinstance(value, bool):
        raise ValueError(f"config key '{path}' must be {kind.__name__}, got {value!r}")
    return value
