"""The package as `pip install .` installs it: outside the source tree, its own stripped copy of
the library found without environment variables, typed, with DIFFMPC_LIB as an override that
takes a file or a directory."""
import os
import pathlib
import subprocess
import sys

import pytest

import diffmpc

REPOSITORY = pathlib.Path(__file__).resolve().parents[2]
PACKAGE = pathlib.Path(diffmpc.__file__).resolve().parent
# (The venv, and so the installed package, may well live inside the repository: .venv/.)
installed = pytest.mark.skipif(PACKAGE == REPOSITORY / "python" / "diffmpc",
                               reason="diffmpc imported from the source tree, not installed")


@installed
def test_the_package_under_test_is_the_installed_one():
    assert (PACKAGE / "py.typed").is_file()
    assert (PACKAGE / "include" / "diffmpc.h").is_file()
    bundled = PACKAGE / "libdiffmpc.so.0"
    assert bundled.is_file()
    if "DIFFMPC_LIB" not in os.environ:
        assert diffmpc.library_path == bundled


@installed
def test_the_bundled_library_is_stripped_of_debug_info():
    # With its debug info the library is ≈ 36 MiB, stripped ≈ 8 MiB (8.1 since the dual-number
    # advection kernels): the size is a coarse guard, the section list below the real check.
    size = (PACKAGE / "libdiffmpc.so.0").stat().st_size
    assert size < 16 * 2**20, f"{size / 2**20:.1f} MiB: debug info not stripped"
    sections = subprocess.run(["readelf", "-S", "-W", str(PACKAGE / "libdiffmpc.so.0")],
                              capture_output=True, text=True, check=True).stdout
    assert ".debug_info" not in sections


def _library_path_with(env_value: str) -> subprocess.CompletedProcess:
    # The same diffmpc this test imported (installed, or a source tree on PYTHONPATH).
    env = dict(os.environ, DIFFMPC_LIB=env_value, PYTHONPATH=str(PACKAGE.parent))
    return subprocess.run([sys.executable, "-c", "import diffmpc; print(diffmpc.library_path)"],
                          capture_output=True, text=True, env=env)


def test_diffmpc_lib_overrides_with_a_file_or_a_directory():
    library = diffmpc.library_path
    as_file = _library_path_with(str(library))
    assert as_file.returncode == 0, as_file.stderr
    assert pathlib.Path(as_file.stdout.strip()) == library
    as_directory = _library_path_with(str(library.parent))
    assert as_directory.returncode == 0, as_directory.stderr
    assert pathlib.Path(as_directory.stdout.strip()).parent == library.parent
    missing = _library_path_with("/nonexistent/libdiffmpc.so.0")
    assert missing.returncode != 0 and "does not exist" in missing.stderr
