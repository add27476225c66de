"""The lifetime of a library object: freed by ``close()``, a ``with`` block, or garbage
collection, whichever comes first."""

from __future__ import annotations

from ctypes import c_void_p
from typing import Any, Callable, ClassVar, Optional


class Handle:
    _free: ClassVar[Optional[Callable[[c_void_p], None]]] = None

    def __init__(self, handle: c_void_p):
        self._handle = handle

    def close(self) -> None:
        """Frees the library object now (also done when garbage-collected); twice is a no-op."""
        if getattr(self, "_handle", None) and self._handle.value:
            type(self)._free(self._handle)
            self._handle = c_void_p()

    def __del__(self) -> None:
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
