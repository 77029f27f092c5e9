"""Name -> class registries, so networks and losses are built from configs by ``type``."""

from __future__ import annotations

__all__ = ["Registry", "ARCHS", "LOSSES"]


class Registry:
    """A mapping from names to classes, filled by the :meth:`register` decorator.

    Parameters
    ----------
    kind : str
        What the registry holds, used in error messages ("network", "loss").
    """

    def __init__(self, kind: str):
        self.kind = kind
        self._items: dict[str, type] = {}

    def register(self, cls: type) -> type:
        """Register ``cls`` under its class name; returns it unchanged (decorator)."""
        name = cls.__name__
        if name in self._items:
            raise KeyError(f"{self.kind} {name!r} registered twice")
        self._items[name] = cls
        return cls

    def names(self) -> tuple[str, ...]:
        return tuple(sorted(self._items))

    def get(self, name: str) -> type:
        if name not in self._items:
            raise ValueError(f"unknown {self.kind} type {name!r}; choose one of {', '.join(self.names())}")
        return self._items[name]

    def build(self, opt: dict):
        """Build from a dict: ``type`` names the class, the other keys are its keyword arguments."""
        if not isinstance(opt, dict) or "type" not in opt:
            raise ValueError(f"{self.kind} options need a 'type' key, got {opt!r}")
        opt = dict(opt)
        cls = self.get(opt.pop("type"))
        try:
            return cls(**opt)
        except TypeError as exc:
            raise ValueError(f"{self.kind} {cls.__name__}: {exc}") from None


ARCHS = Registry("network")
LOSSES = Registry("loss")
