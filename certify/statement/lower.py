"""The registry of lower-bound methods (protocol: :mod:`certify.statement.lowerbase`).

``REGISTRY`` maps a ``montecarlo.domain`` name to its member; the pipeline, the certificate
builder and the certificate schema (the ``lower_bound`` union) read it. The two built-in
members are the grid statement and the Kac–Rice box bound. A new method is one module with a
class following :class:`~certify.statement.lowerbase.LowerBound` and one :func:`register` call.
"""

from __future__ import annotations

from collections.abc import Callable

from certify.base.errors import ArgumentError
from certify.statement.lower_box import KacRiceBox
from certify.statement.lower_grid import GridBound
from certify.statement.lowerbase import LowerBound

__all__ = ["REGISTRY", "member", "on_register", "register", "unregister"]

REGISTRY: dict[str, LowerBound] = {"box": KacRiceBox(), "grid": GridBound()}

_listeners: list[Callable[[], None]] = []


def member(name: str) -> LowerBound:
    """The member named ``name`` (a ``montecarlo.domain`` value)."""
    try:
        return REGISTRY[name]
    except KeyError:
        known = ", ".join(map(repr, REGISTRY))
        raise ArgumentError(
            f"montecarlo.domain: {name!r} is not a lower-bound method ({known})"
        ) from None


def register(bound: LowerBound) -> None:
    """Add (or replace) a member; the certificate schema's ``lower_bound`` union follows."""
    REGISTRY[bound.name] = bound
    for listener in _listeners:
        listener()


def unregister(name: str) -> None:
    """Remove a member (tests); the built-in ones stay."""
    if name in ("box", "grid"):
        raise ArgumentError(f"{name!r} is a built-in lower-bound method")
    REGISTRY.pop(name, None)
    for listener in _listeners:
        listener()


def on_register(listener: Callable[[], None]) -> None:
    """Call ``listener()`` whenever the registry changes (the certificate schema rebuilds)."""
    _listeners.append(listener)
