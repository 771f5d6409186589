"""One pattern for every "pick an implementation by name" table in the project.

Detector backends, motion filters, affinities and sensor models are each a :class:`Registry`: a name maps to an
entry, given either directly or as a ``"module:attribute"`` string that is imported on first use (so an entry
with heavy dependencies, such as a torch model, costs nothing until it is asked for). An unknown name raises
``ValueError`` listing the valid names, so a typo in a config file names its own fix.

To add an entry, call ``register`` on the module-level registry of its kind (or add a line to the table it is
built from); nothing else needs to change.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from typing import Generic, TypeVar

T = TypeVar("T")


class Registry(Generic[T]):
    """Entries of one kind, by name.

    Args:
        kind: what the entries are, for error messages ("detector backend", "Hesai model").
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, T | str] = {}

    def register(self, name: str, entry: T | str, *, replace: bool = False) -> None:
        """Add ``entry`` under ``name``; a ``"module:attribute"`` string is imported lazily on first ``get``.

        Raises:
            ValueError: ``name`` is already taken and ``replace`` is False.
        """
        if not name or name != name.strip():
            raise ValueError(f"{self.kind} name must be a non-empty string without surrounding spaces: {name!r}")
        if name in self._entries and not replace:
            raise ValueError(f"{self.kind} {name!r} is already registered")
        self._entries[name] = entry

    def get(self, name: str) -> T:
        """The entry registered as ``name``.

        Raises:
            ValueError: no such name (the message lists the valid ones).
        """
        try:
            entry = self._entries[name]
        except KeyError:
            raise ValueError(f"unknown {self.kind} {name!r}; valid: {', '.join(self.names())}") from None
        if isinstance(entry, str):
            module_name, sep, attr = entry.partition(":")
            if not sep:
                raise ValueError(f"{self.kind} {name!r}: lazy entry must be 'module:attribute', got {entry!r}")
            loaded: T = getattr(importlib.import_module(module_name), attr)
            self._entries[name] = loaded
            return loaded
        return entry

    def names(self) -> list[str]:
        """Every registered name, sorted."""
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())

    def __len__(self) -> int:
        return len(self._entries)
