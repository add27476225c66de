"""diffmpc.plots draws the paper's figures (PNG and SVG) from the CSV files the examples write:
the IPF figures from a short run of the Python example, the swimmer's three panels from a CSV in
the layout of c_examples/swimmer_mpc.c, and the command line over a directory."""
import csv
import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")
from diffmpc import plots  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "examples"))
import ipf_mpc  # noqa: E402

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def assert_figure(path):
    assert path.exists(), path
    data = path.read_bytes()
    if path.suffix == ".png":
        assert data.startswith(PNG_SIGNATURE) and len(data) > 20_000, path
    else:
        assert b"<svg" in data[:2000] and len(data) > 5_000, path


def test_the_ipf_figures_are_drawn_from_the_example_csv(tmp_path):
    run = ipf_mpc.run_loop("diffmpc", steps=3)
    written = ipf_mpc.write_outputs(run, "diffmpc", str(tmp_path))
    for name in ("ipf_diffmpc_python_setpoints_sizes", "ipf_diffmpc_python_losses"):
        for suffix in (".png", ".svg"):
            assert str(tmp_path / (name + suffix)) in written
            assert_figure(tmp_path / (name + suffix))
    # The long-format loss history holds every iteration the library reported.
    with open(tmp_path / "ipf_diffmpc_python_loss_history.csv") as f:
        rows = list(csv.DictReader(f))
    assert sum(r["problem"] == "mpc" and r["step"] == "0" for r in rows) == len(run["mpc_history"][0])


def write_swimmer_csv(path, cycles=12):
    rng = np.random.default_rng(1)
    fields = ["cycle", "E", "P_thrust", "P_osc", "eta_hat", "eta_used", "residual_thrust",
              "residual_osc", "estimated", "time_cycle_s"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for t in range(cycles):
            eta = 1e-3 * (1 + np.exp(-t / 2))
            w.writerow([t, 0.02 - 0.1 * np.exp(-t / 3) + 0.002 * rng.normal(), -1.0, 50.0, eta,
                        eta, 1e-2 * np.exp(-t), 2e-2 * np.exp(-t), int(t % 5 == 4), 1.0])


def test_the_swimmer_figure_has_the_offline_reference_from_its_side_file(tmp_path):
    write_swimmer_csv(tmp_path / "swimmer_diffmpc.csv")
    (tmp_path / "swimmer_diffmpc_offline.csv").write_text("offline_E,gradient_steps\n0.0196,40\n")
    written = plots.swimmer_figure(tmp_path / "swimmer_diffmpc.csv")
    assert [p.name for p in written] == ["swimmer_diffmpc.png", "swimmer_diffmpc.svg"]
    for path in written:
        assert_figure(path)
    assert b"0.0196" in (tmp_path / "swimmer_diffmpc.svg").read_bytes()  # the legend's value


def test_the_command_line_draws_every_csv_of_a_directory(tmp_path):
    run = ipf_mpc.run_loop("paper", steps=2)
    ipf_mpc.write_outputs(run, "paper", str(tmp_path / "runs"))
    write_swimmer_csv(tmp_path / "runs" / "swimmer_paper-adam.csv")
    out = tmp_path / "figures"
    done = subprocess.run([sys.executable, "-m", "diffmpc.plots", str(tmp_path / "runs"),
                           "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    names = sorted(p.name for p in out.iterdir())
    assert names == sorted(f"{stem}.{fmt}" for fmt in ("png", "svg") for stem in (
        "ipf_paper_python_setpoints_sizes", "ipf_paper_python_losses", "swimmer_paper-adam"))


def test_both_ipf_variants_in_a_directory_give_the_side_by_side_figure(tmp_path):
    for variant in ("paper", "diffmpc"):
        ipf_mpc.write_outputs(ipf_mpc.run_loop(variant, steps=3), variant, str(tmp_path))
    written = plots.draw([tmp_path], formats=("png", "svg"))
    for suffix in (".png", ".svg"):
        assert tmp_path / ("ipf_quality" + suffix) in written
        assert_figure(tmp_path / ("ipf_quality" + suffix))
    svg = (tmp_path / "ipf_quality.svg").read_bytes()
    assert b"paper solvers" in svg and b"diffmpc solvers" in svg


def write_swimmer_cy_csv(path, cycles=10, rate=0.5, standard_errors=False):
    fields = ["cycle", "E", "eta_0", "lambda", "n", "rel_eta_0", "rel_lambda", "rel_n",
              "condition", "min_eigenvalue"]
    if standard_errors:
        fields += ["se_log_eta_0", "se_log_lambda", "se_n", "se_known_log_eta_0",
                   "se_known_log_lambda", "se_known_n"]
    fields += ["mpc_s", "estimation_s", "diagnostics_s"]
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(fields)
        for t in range(cycles):
            rel = np.exp(-rate * t) * np.array([0.5, -1.0, 0.3])
            cond = "inf" if t == 0 else 1e6 * np.exp(-rate * t)
            se = ["inf"] * 6 if t == 0 else [0.02, 0.05, 0.01, 0.03, 0.06, 0.012]
            w.writerow([t, 0.01 * t, 2e-3 * (1 + rel[0]), 1 + rel[1], 0.6 * (1 + rel[2]),
                        *rel, cond, 1e-3 * t, *(se if standard_errors else []), 1.0, 1.0, 1.0])


def test_the_carreau_yasuda_runs_of_one_grid_share_one_figure(tmp_path):
    write_swimmer_cy_csv(tmp_path / "swimmer_cy_reduced_plain.csv", rate=0.1)
    write_swimmer_cy_csv(tmp_path / "swimmer_cy_reduced_excitation.csv", rate=0.5)
    written = plots.draw([tmp_path])
    assert sorted(p.name for p in written) == ["swimmer_cy_reduced.png", "swimmer_cy_reduced.svg"]
    for path in written:
        assert_figure(path)
    svg = (tmp_path / "swimmer_cy_reduced.svg").read_bytes()
    assert b"plain" in svg and b"excitation" in svg  # one legend entry per run


def test_noisy_carreau_yasuda_runs_get_one_figure_per_noise_level_with_the_predicted_spread(
        tmp_path):
    write_swimmer_cy_csv(tmp_path / "swimmer_cy_reduced_plain.csv")
    for run in ("1e-5_plain_s1", "1e-5_plain_s2", "1e-5_excitation_s1", "1e-4_plain_s1"):
        write_swimmer_cy_csv(tmp_path / f"swimmer_cy_reduced_noise_{run}.csv",
                             standard_errors=True)
    written = plots.draw([tmp_path])
    assert sorted(p.name for p in written) == [
        "swimmer_cy_reduced.png", "swimmer_cy_reduced.svg",
        "swimmer_cy_reduced_noise_1e-4.png", "swimmer_cy_reduced_noise_1e-4.svg",
        "swimmer_cy_reduced_noise_1e-5.png", "swimmer_cy_reduced_noise_1e-5.svg"]
    for path in written:
        assert_figure(path)
    noisy = (tmp_path / "swimmer_cy_reduced_noise_1e-5.svg").read_bytes()
    assert b"plain s2" in noisy and b"excitation s1" in noisy
    assert noisy.count(b"plain: predicted spread") == 1  # one entry for the variant's seeds
    assert b"plain s2" not in (tmp_path / "swimmer_cy_reduced_noise_1e-4.svg").read_bytes()
    assert b"predicted spread" not in (tmp_path / "swimmer_cy_reduced.svg").read_bytes()


def write_sensitivity_csv(path, levels=(0.0, 1e-4, 1e-2), cycles=6):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["level", "cycle", "E", "error_used", "error_open", "u", "gradient"])
        for level in levels:
            for t in range(cycles):
                w.writerow([level, t, 0.01 * t - level, level, 0.4, "0.1 0.2", "1e-2 3e-3"])


def test_sensitivity_runs_of_one_stem_share_one_figure_with_a_panel_per_variant(tmp_path):
    for variant in ("adam1e-8", "adam5e-2"):
        write_sensitivity_csv(tmp_path / f"swimmer_small_mpc_sensitivity_{variant}.csv")
    written = plots.draw([tmp_path])
    assert sorted(p.name for p in written) == ["swimmer_small_mpc_sensitivity.png",
                                               "swimmer_small_mpc_sensitivity.svg"]
    for path in written:
        assert_figure(path)
    svg = (tmp_path / "swimmer_small_mpc_sensitivity.svg").read_bytes()
    assert b"adam1e-8" in svg and b"adam5e-2" in svg and b"true state" in svg
