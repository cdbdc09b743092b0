"""References that let an env, its managers and its graphs be freed as soon as they are dropped.

An env's memory (on a GPU, the Warp model and data of every world) should go when the last
reference to it goes. Reference cycles defeat that: CPython frees a cycle only when its cycle
collector runs, which a few large objects rarely trigger, so a sweep that builds env after env
kept each one's memory while building the next. The links that would close a cycle here are
weak: the env's hooks back to the managers that wrap it, and a graphed callable back to the
object whose method it replays.
"""

from __future__ import annotations

import inspect
import weakref
from collections.abc import Callable, Iterator
from typing import Any


class WeakHooks:
    """A list of hooks that holds bound methods weakly, plain functions as they are.

    A manager wraps the env and registers its methods here; the env holding them strongly
    would make env and manager keep each other alive. A hook whose object is gone is skipped
    and forgotten: dropping a wrapper drops what it did.
    """

    def __init__(self) -> None:
        self._refs: list[Callable[[], Callable | None] | Callable] = []

    @staticmethod
    def _ref(hook: Callable):
        if not callable(hook):
            raise TypeError(f"a hook must be callable, got {type(hook).__name__}")
        return weakref.WeakMethod(hook) if inspect.ismethod(hook) else hook

    def append(self, hook: Callable) -> None:
        self._refs.append(self._ref(hook))

    def insert(self, index: int, hook: Callable) -> None:
        self._refs.insert(index, self._ref(hook))

    def __iter__(self) -> Iterator[Callable]:
        live = [(ref, ref() if isinstance(ref, weakref.WeakMethod) else ref) for ref in self._refs]
        self._refs = [ref for ref, hook in live if hook is not None]
        return iter([hook for _, hook in live if hook is not None])

    def __len__(self) -> int:
        return sum(1 for _ in self)


def weak_method(method: Callable[..., Any]) -> Callable[..., Any]:
    """``method`` called through a weak reference to its object.

    For a callable stored by the object it calls back into (a graph of its own method): a strong
    bound method there would be a cycle. Calling it after the object is gone raises.
    """
    ref = weakref.WeakMethod(method)
    name = method.__qualname__

    def call(*args, **kwargs):
        bound = ref()
        if bound is None:
            raise ReferenceError(f"{name} was called after its object was freed")
        return bound(*args, **kwargs)

    call.__qualname__ = call.__name__ = f"weak {name}"
    return call
