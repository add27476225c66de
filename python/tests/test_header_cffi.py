"""The generated header parses with cffi's cdef, and agrees with the ctypes module: the same
struct layouts and the same enum values."""
import ctypes
import pathlib
import re

import cffi
import pytest

import diffmpc

HEADER = pathlib.Path(__file__).resolve().parents[2] / "include" / "diffmpc.h"


def cdef_text() -> str:
    """The header minus what cdef cannot take: the C++ guards and the preprocessor lines other
    than integer #defines (which cdef supports)."""
    out, skipping = [], False
    for line in HEADER.read_text().splitlines():
        if line.startswith("#ifdef __cplusplus"):
            skipping = True
            continue
        if skipping:
            skipping = not line.startswith("#endif")
            continue
        if line.startswith("#"):
            if re.match(r"#define DMPC_\w+ \d+$", line):
                out.append(line)
            continue
        out.append(line)
    return "\n".join(out)


@pytest.fixture(scope="module")
def ffi():
    ffi = cffi.FFI()
    ffi.cdef(cdef_text())
    return ffi


def test_header_parses_with_cffi(ffi):
    assert ffi.typeof("DmpcStatus (*)(const char *, DmpcPlant **)") is not None


@pytest.mark.parametrize("name", ["DmpcDims", "DmpcSolveInfo", "DmpcMpcOptions",
                                  "DmpcEstimatorOptions", "DmpcCustomTerm"])
def test_struct_layouts_agree_with_ctypes(ffi, name):
    struct = getattr(diffmpc, name)
    assert ffi.sizeof(name) == ctypes.sizeof(struct)
    fields = [f for f, _ in struct._fields_]
    assert [f for f, _ in ffi.typeof(name).fields] == fields
    for field in fields:
        assert ffi.offsetof(name, field) == getattr(struct, field).offset, field


def test_enum_values_agree_with_the_module(ffi):
    library = ffi.dlopen(str(diffmpc.library_path))
    for code, name in diffmpc.STATUS.items():
        assert getattr(library, name) == code
    assert library.DMPC_MPC_PROJECTED_QUASI_NEWTON == diffmpc.MPC_SOLVERS["projected_quasi_newton"]
    assert library.DMPC_ESTIMATOR_LEVENBERG_MARQUARDT == diffmpc.ESTIMATOR_SOLVERS["levenberg_marquardt"]
    assert library.DMPC_REPARAM_LOG == diffmpc.REPARAM["log"]
    assert library.DMPC_SOLVE_STALLED == 3 and diffmpc.SOLVE_STATUS[3] == "stalled"
    assert library.DMPC_ABI_VERSION == diffmpc.abi_version()
    ffi.dlclose(library)


def test_header_function_signatures_have_matching_arity(ffi):
    library = ffi.dlopen(str(diffmpc.library_path))
    for name, (_restype, argtypes) in diffmpc.FUNCTIONS.items():
        assert len(ffi.typeof(getattr(library, name)).args) == len(argtypes), name
    ffi.dlclose(library)
