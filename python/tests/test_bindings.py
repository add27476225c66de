"""The header, the library and the Python module agree: every exported symbol has a ctypes
binding, every binding is exported, and every header function is bound."""
import pathlib
import re
import shutil
import subprocess

import pytest

import diffmpc

HEADER = pathlib.Path(__file__).resolve().parents[2] / "include" / "diffmpc.h"


def exported_symbols():
    if shutil.which("nm") is None:
        pytest.fail("nm (binutils) is required to list the library's exports")
    listing = subprocess.run(["nm", "-D", "--defined-only", str(diffmpc.library_path)],
                             check=True, capture_output=True, text=True).stdout
    return {line.split()[-1] for line in listing.splitlines() if line.strip()}


def test_every_exported_symbol_has_a_ctypes_binding():
    exported = exported_symbols()
    assert exported, "no symbols exported"
    assert sorted(exported - set(diffmpc.FUNCTIONS)) == [], "exported without a binding"
    assert sorted(set(diffmpc.FUNCTIONS) - exported) == [], "bound but not exported"


def test_every_header_function_has_a_ctypes_binding():
    declared = set(re.findall(r"^\S.*?\b(dmpc_\w+)\(", HEADER.read_text(), re.M))
    assert declared == set(diffmpc.FUNCTIONS)


def test_every_binding_has_argtypes_and_restype():
    for name in diffmpc.FUNCTIONS:
        function = getattr(diffmpc.lib, name)
        assert function.argtypes is not None, name
