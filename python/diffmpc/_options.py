"""Options dicts -> the C options structs, solvers given by enum or by name."""

from __future__ import annotations

from ctypes import Structure, byref, c_size_t
from enum import IntEnum
from typing import Any, Callable, Dict, Mapping, Optional, Type

import numpy as np

from ._arrays import pointer
from ._library import SIZE_MAX
from .status import check


def enum_value(enum: Type[IntEnum], value: Any, what: str) -> int:
    """An enum member, its lower-case name, or its number."""
    if isinstance(value, str):
        try:
            return enum[value.upper()].value
        except KeyError:
            names = sorted(member.name.lower() for member in enum)
            raise ValueError(f"{what}: unknown {enum.__name__} {value!r} (known: {names})") from None
    return enum(value).value


def fill(struct: Structure, overrides: Optional[Mapping[str, Any]],
         enums: Dict[str, Type[IntEnum]], what: str) -> Structure:
    for key, value in (overrides or {}).items():
        if key == "struct_size" or key not in dict(struct._fields_):
            known = ", ".join(k for k, _ in struct._fields_ if k != "struct_size")
            raise KeyError(f"{what}: unknown option {key!r} (known: {known})")
        if key in enums:
            value = enum_value(enums[key], value, f"{what}: {key}")
        elif key in ("warm_start", "warm_start_moments"):
            value = 1 if value else 0
        elif key == "checkpoint_states" and value in ("auto", "all"):
            value = 0 if value == "auto" else SIZE_MAX
        setattr(struct, key, value)
    return struct


def history(function: Callable, handle) -> np.ndarray:
    """A loss history: ask for its length, then copy it."""
    n = c_size_t(0)
    check(function(handle, None, 0, byref(n)))
    out = np.empty(n.value)
    check(function(handle, *pointer(out), byref(n)))
    return out
