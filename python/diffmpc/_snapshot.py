"""Save/restore blobs through the C ABI, and the pickle support built on them: an object is
pickled as how to create it again (plant config, objective, options) plus its saved blob."""

from __future__ import annotations

import ctypes
from ctypes import byref, c_size_t
from typing import Callable, Optional, Tuple

from .status import check


def save(function: Callable, handle) -> bytes:
    """A snapshot: ask for its size, then copy it."""
    n = c_size_t(0)
    check(function(handle, None, 0, byref(n)))
    buf = (ctypes.c_uint8 * max(1, n.value))()
    check(function(handle, buf, n.value, byref(n)))
    return bytes(buf[:n.value])


def restore(function: Callable, handle, blob: bytes) -> None:
    data = bytes(blob)
    buf = (ctypes.c_uint8 * max(1, len(data))).from_buffer_copy(data or b"\0")
    check(function(handle, buf, len(data)))


def require_spec(spec: Optional[Tuple[str, object]], what: str) -> Tuple[str, object]:
    """How the object's plant was made; a plant of callbacks cannot be made again."""
    if spec is None:
        raise TypeError(f"{what} cannot be pickled: its plant was made from callbacks, which "
                        f"cannot be re-created; use save() and restore() into an object you "
                        f"create yourself")
    return spec


def make_plant(spec: Tuple[str, object]):
    from .plant import Plant

    kind, value = spec
    if kind == "default":
        return Plant.default(str(value))
    return Plant(value.decode() if isinstance(value, bytes) else str(value))
