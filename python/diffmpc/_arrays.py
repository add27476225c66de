"""numpy arrays <-> the C ABI's (pointer, length) pairs, with the shapes checked in Python (the
library checks lengths only, so a (10, 2) sequence for nu = 1 would otherwise read as 20 steps)."""

from __future__ import annotations

import ctypes
import json
from typing import Any, Mapping, Optional, Tuple, Union

import numpy as np
import numpy.typing as npt

from .status import DiffmpcError, Status

ArrayLike = npt.ArrayLike
#: A JSON document: a mapping (serialised with :func:`json.dumps`) or the JSON text itself.
Json = Union[Mapping[str, Any], str]

_d = ctypes.POINTER(ctypes.c_double)


def shape_error(name: str, shape: Tuple[int, ...], expected: str) -> DiffmpcError:
    return DiffmpcError(Status.ERROR_LENGTH_MISMATCH,
                        f"{name} has shape {tuple(shape)}, expected {expected}")


def vector(values: ArrayLike, name: str) -> np.ndarray:
    """A contiguous float64 vector; a scalar or a 1-D array (the library checks the length)."""
    array = np.ascontiguousarray(values, dtype=np.float64)
    if array.ndim > 1:
        raise shape_error(name, array.shape, "a vector")
    return array.reshape(-1)


def optional_vector(values: Optional[ArrayLike], name: str) -> Optional[np.ndarray]:
    return None if values is None else vector(values, name)


def sequence(values: ArrayLike, name: str, width: int, width_name: str) -> np.ndarray:
    """A contiguous float64 (steps, width) array from a 2-D array of that width, or from a 1-D
    array when width is 1 (one value per step)."""
    array = np.ascontiguousarray(values, dtype=np.float64)
    if array.ndim == 1 and width == 1:
        return array.reshape(-1, 1)
    if array.ndim != 2 or array.shape[1] != width:
        raise shape_error(name, array.shape, f"(steps, {width_name} = {width})")
    return array


def pointer(array: Optional[np.ndarray]):
    """The (pointer, length) pair of an array; (NULL, 0) for None."""
    if array is None:
        return None, 0
    return array.ctypes.data_as(_d), array.size


def json_text(document: Json) -> bytes:
    return (document if isinstance(document, str) else json.dumps(document)).encode()
