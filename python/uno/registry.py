"""Name-to-thing tables: one :class:`Registry` per kind (architectures, BEV heads, datasets, loss modes),
and the preset helpers (`named_preset`, `replace_nested`), so that the CLI's choices, configuration errors
and builders read the same names.

    ARCHITECTURES = Registry("architecture", {"uno": build_uno, "4docc": build_occ4d})
    build = ARCHITECTURES.get(name)      # ValueError naming the valid ones when ``name`` is unknown
"""

import dataclasses
from typing import Any, Callable, Dict, Iterator, List, Mapping, Optional


class Registry(Mapping):
    """An ordered mapping of names to builders (or values) of one ``kind``: filled when made or by
    :meth:`register`, never changed through the mapping interface."""

    def __init__(self, kind: str, entries: Optional[Mapping[str, Any]] = None):
        self.kind = kind
        self._entries: Dict[str, Any] = dict(entries or {})

    def register(self, name: str) -> Callable:
        """Decorator: ``@REGISTRY.register("name")`` adds the function or class below it."""
        def add(obj):
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} is registered twice")
            self._entries[name] = obj
            return obj
        return add

    def get(self, name: str, where: str = "") -> Any:
        """The entry of ``name``; ValueError naming ``where`` (a config key or argument) and the valid names."""
        if name not in self._entries:
            raise ValueError(f"{where or self.kind} must be one of {self.names()}, got {name!r}")
        return self._entries[name]

    def names(self) -> List[str]:
        """The registered names, in registration order."""
        return list(self._entries)

    def __getitem__(self, name: str) -> Any:
        return self.get(name)

    def __iter__(self) -> Iterator[str]:
        return iter(self._entries)

    def __len__(self) -> int:
        return len(self._entries)


def named_preset(table: Mapping[str, Any], name: str, owner: str, **overrides) -> Any:
    """The dataclass preset ``table[name]`` with fields ``overrides`` replaced; ValueError naming ``owner``
    (``ModelConfig.preset``) and the valid names when ``name`` is unknown."""
    if name not in table:
        raise ValueError(f"{owner}: argument 'name' must be one of {sorted(table)}, got {name!r}")
    return dataclasses.replace(table[name], **overrides)


def replace_nested(config, overrides: Mapping):
    """``dataclasses.replace`` that descends into dataclass fields given as mappings; ValueError naming an
    unknown field."""
    values = {}
    for name, value in overrides.items():
        if not hasattr(config, name):
            raise ValueError(f"{type(config).__name__} has no field '{name}'")
        current = getattr(config, name)
        values[name] = (replace_nested(current, value)
                        if dataclasses.is_dataclass(current) and isinstance(value, dict) else value)
    return dataclasses.replace(config, **values)
