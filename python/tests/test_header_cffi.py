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
                                  "DmpcEstimatorOptions", "DmpcCustomTerm",
                                  "DmpcIdentifiability"])
def test_struct_layouts_agree_with_ctypes(ffi, name):
    struct = getattr(diffmpc, name)
    assert ffi.sizeof(name) == ctypes.sizeof(struct)
    fields = [f for f, _ in struct._fields_]
    assert [f for f, _ in ffi.typeof(name).fields] == fields
    for field in fields:
        assert ffi.offsetof(name, field) == getattr(struct, field).offset, field


def test_enum_values_agree_with_the_module(ffi):
    library = ffi.dlopen(str(diffmpc.library_path))
    for status in diffmpc.Status:
        assert getattr(library, status.c_name) == status
    for status in diffmpc.SolveStatus:
        assert getattr(library, status.c_name) == status
    for prefix, enum in (("DMPC_MPC_", diffmpc.MpcSolver),
                         ("DMPC_ESTIMATOR_", diffmpc.EstimatorSolver),
                         ("DMPC_REPARAM_", diffmpc.Reparameterization)):
        for member in enum:
            assert getattr(library, prefix + member.name) == member
    # ... and the module has every enumerator the header declares.
    declared = set(re.findall(r"^\s+(DMPC_\w+) = \d+,", HEADER.read_text(), re.M))
    bound = {s.c_name for s in diffmpc.Status} | {s.c_name for s in diffmpc.SolveStatus}
    bound |= {"DMPC_MPC_" + m.name for m in diffmpc.MpcSolver}
    bound |= {"DMPC_ESTIMATOR_" + m.name for m in diffmpc.EstimatorSolver}
    bound |= {"DMPC_REPARAM_" + m.name for m in diffmpc.Reparameterization}
    assert declared == bound
    assert library.DMPC_ABI_VERSION == diffmpc.abi_version()
    ffi.dlclose(library)


def test_header_function_signatures_have_matching_arity(ffi):
    library = ffi.dlopen(str(diffmpc.library_path))
    for name, (_restype, argtypes) in diffmpc.FUNCTIONS.items():
        assert len(ffi.typeof(getattr(library, name)).args) == len(argtypes), name
    ffi.dlclose(library)
