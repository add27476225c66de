"""The README's snippets run as written: every ```python block with the installed package, and
the ```c program built with the README's own pkg-config line against the installed C package
(``$DIFFMPC_PREFIX``, default build/install) and run."""
import os
import pathlib
import re
import shutil
import subprocess
import sys

import pytest

REPOSITORY = pathlib.Path(__file__).resolve().parents[2]
README = (REPOSITORY / "README.md").read_text()
PREFIX = pathlib.Path(os.environ.get("DIFFMPC_PREFIX", REPOSITORY / "build" / "install"))


def blocks(language: str):
    return re.findall(rf"^```{language}\n(.*?)^```", README, re.M | re.S)


def test_the_readme_has_the_snippets_this_test_runs():
    assert len(blocks("python")) >= 1
    assert len(blocks("c")) == 1
    assert [b for b in blocks("sh") if "pkg-config --cflags" in b]


@pytest.mark.parametrize("index", range(len(blocks("python"))))
def test_python_snippet_runs(index, tmp_path):
    script = tmp_path / f"snippet_{index}.py"
    script.write_text(blocks("python")[index])
    done = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr


def test_c_snippet_builds_with_the_pkg_config_line_and_runs(tmp_path):
    if not (PREFIX / "lib" / "pkgconfig" / "diffmpc.pc").is_file():
        pytest.skip(f"no installed C package at {PREFIX} (scripts/test.sh installs one)")
    if shutil.which("pkg-config") is None or shutil.which("cc") is None:
        pytest.skip("pkg-config or cc missing")
    # The pkg-config block is written for the repository root, where build/install is the
    # prefix: give it the same layout here.
    (tmp_path / "build").mkdir()
    (tmp_path / "build" / "install").symlink_to(PREFIX.resolve(), target_is_directory=True)
    (tmp_path / "my_controller.c").write_text(blocks("c")[0])
    shell = next(b for b in blocks("sh") if "pkg-config --cflags" in b)
    env = {k: v for k, v in os.environ.items() if k not in ("PKG_CONFIG_PATH", "LD_LIBRARY_PATH")}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", shell], cwd=tmp_path, env=env,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "theta-hat 0.500000 0.200000" in done.stdout, done.stdout
