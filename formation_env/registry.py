"""Named catalogues of the package's concepts, one per concept (imports nothing of ours).

Worlds, leader programs, formation presets and policies each have one
:class:`Registry`; the env, the command line and every application read it and
never list the names by hand. Adding one is a module plus one line::

    from formation_env.leaders import LEADERS, LeaderProgram

    @LEADERS.register("zigzag", summary="straight with a periodic turn")
    class Zigzag(LeaderProgram):
        ...

after which ``leader="zigzag"`` works in the env, ``--leader zigzag`` on the
command line, and recipes may name it.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Generic, TypeVar

T = TypeVar("T")


@dataclass(frozen=True)
class Entry(Generic[T]):
    """One registered thing: its name, the object (a class or a factory), a one-line summary."""

    name: str
    obj: T
    summary: str = ""


class Registry(Generic[T]):
    """An ordered catalogue of named things of one ``kind`` (``"world"``, ``"leader program"``, ...).

    ``registry[name]`` is the registered object; an unknown name is a ``ValueError``
    that lists the known ones. Iterating gives the names in registration order.
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._entries: dict[str, Entry[T]] = {}

    def register(self, name: str, obj: T | None = None, *, summary: str = "") -> Callable[[T], T] | T:
        """Register ``obj`` under ``name``; without ``obj``, a decorator that registers what it wraps.

        A name already taken is a ``ValueError``: registries never shadow silently."""
        if not isinstance(name, str) or not name or name != name.strip():
            raise ValueError(f"a {self.kind} name must be a non-empty string without surrounding blanks, got {name!r}")

        def add(thing: T) -> T:
            if name in self._entries:
                raise ValueError(f"{self.kind} {name!r} is already registered")
            self._entries[name] = Entry(name, thing, summary)
            return thing

        return add if obj is None else add(obj)

    def unregister(self, name: str) -> None:
        """Remove ``name`` (for tests and plug-ins that register temporarily)."""
        self.entry(name)
        del self._entries[name]

    def entry(self, name: str) -> Entry[T]:
        """The entry of ``name``, or ``ValueError`` listing the known names."""
        try:
            return self._entries[name]
        except (KeyError, TypeError):
            raise ValueError(f"unknown {self.kind} {name!r}; choose one of {list(self._entries)}") from None

    def __getitem__(self, name: str) -> T:
        return self.entry(name).obj

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def names(self) -> tuple[str, ...]:
        """The registered names, in registration order."""
        return tuple(self._entries)

    def items(self) -> list[tuple[str, T]]:
        """``(name, object)`` pairs, in registration order."""
        return [(e.name, e.obj) for e in self._entries.values()]

    def __repr__(self) -> str:
        return f"Registry({self.kind!r}, {list(self._entries)})"
