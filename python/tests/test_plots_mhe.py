"""diffmpc.plots draws the swimmer MHE figure from CSVs in the layout examples/swimmer_mhe.rs
writes (<stem>_state.csv, whose last row holds only the final estimate, and <stem>_coupled.csv),
and the command line routes them to it instead of the swimmer loop's figure."""
import subprocess
import sys

import pytest

pytest.importorskip("matplotlib")
from diffmpc import plots  # noqa: E402


def write_mhe_csvs(directory, stem="swimmer_small_mhe", cycles=5, coupled=True):
    state = ["cycle,error_mhe,error_open_loop,reduction,E_estimated,E_true_state,mhe_status,"
             "mhe_iterations,mhe_loss,mhe_wall_s,mhe_cpu_s,mpc_wall_s"]
    for t in range(cycles):
        err, open_loop = 0.48 * 0.4 ** t, 0.48 * 0.7 ** t
        state.append(f"{t},{err},{open_loop},{open_loop / err},{0.01 * t - 0.05},{0.011 * t - 0.05},"
                     f"MaxIterations,10,{1e3 * 0.3 ** t},5.0,2.0,3.0")
    state.append(f"{cycles},{0.48 * 0.4 ** cycles},{0.48 * 0.7 ** cycles},1.0,,,,,,,,")
    (directory / f"{stem}_state.csv").write_text("\n".join(state) + "\n")
    if coupled:
        rows = ["cycle,eta_hat,eta_error,error_mhe,mhe_status,mhe_iterations,mhe_loss,mhe_wall_s,"
                "mhe_cpu_s"]
        rows += [f"{t},{1e-3 * (1 + 0.5 ** (t + 1))},{0.5 ** (t + 1)},0.1,MaxIterations,20,1.0,"
                 "9.0,4.0" for t in range(cycles)]
        (directory / f"{stem}_coupled.csv").write_text("\n".join(rows) + "\n")


def test_the_mhe_figure_has_the_error_the_efficiencies_and_the_coupled_viscosity(tmp_path):
    write_mhe_csvs(tmp_path)
    written = plots.swimmer_mhe_figure(tmp_path / "swimmer_small_mhe_state.csv")
    assert [p.name for p in written] == ["swimmer_small_mhe.png", "swimmer_small_mhe.svg"]
    svg = (tmp_path / "swimmer_small_mhe.svg").read_text()
    for label in ("open-loop model", "MPC on the true x", "coupled MHE", "(c) coupled"):
        assert label in svg, label


def test_without_a_coupled_run_the_figure_has_two_panels(tmp_path):
    write_mhe_csvs(tmp_path, coupled=False)
    plots.swimmer_mhe_figure(tmp_path / "swimmer_small_mhe_state.csv", formats=("svg",))
    svg = (tmp_path / "swimmer_small_mhe.svg").read_text()
    assert "(b) swimming efficiency" in svg and "(c) coupled" not in svg


def test_a_coupled_loops_viscosity_in_the_state_csv_is_the_third_panel(tmp_path):
    cycles = 4
    state = ["cycle,error_mhe,error_open_loop,reduction,E_estimated,E_true_state,mhe_status,"
             "mhe_iterations,mhe_loss,mhe_wall_s,mhe_cpu_s,mpc_wall_s,eta_used,eta_hat,eta_error"]
    for t in range(cycles):
        eta = 1e-3 * (1 + 0.5 ** (t + 1))
        state.append(f"{t},0.1,0.4,4.0,0.01,0.02,MaxIterations,40,1.0,5.0,2.0,3.0,"
                     f"{1e-3 * (1 + 0.5 ** t)},{eta},{0.5 ** (t + 1)}")
    state.append(f"{cycles},0.1,0.4,4.0,,,,,,,,,,1.01e-3,1e-2")
    (tmp_path / "swimmer_small_mhe_coupled_loop_state.csv").write_text("\n".join(state) + "\n")
    # Through the command line: the coupled loop's _state.csv is a run, not a side file.
    done = subprocess.run([sys.executable, "-m", "diffmpc.plots", str(tmp_path), "--formats", "svg"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    svg = (tmp_path / "swimmer_small_mhe_coupled_loop.svg").read_text()
    assert "(c) η̂ of the coupled MHE" in svg


def test_a_known_viscosity_in_the_state_csv_adds_no_panel(tmp_path):
    state = ["cycle,error_mhe,error_open_loop,reduction,E_estimated,E_true_state,mhe_status,"
             "mhe_iterations,mhe_loss,mhe_wall_s,mhe_cpu_s,mpc_wall_s,eta_used,eta_hat,eta_error",
             "0,0.1,0.4,4.0,0.01,0.02,MaxIterations,40,1.0,5.0,2.0,3.0,1e-3,1e-3,0.0",
             "1,0.1,0.4,4.0,,,,,,,,,,1e-3,0.0"]
    (tmp_path / "swimmer_small_mhe_state.csv").write_text("\n".join(state) + "\n")
    plots.swimmer_mhe_figure(tmp_path / "swimmer_small_mhe_state.csv", formats=("svg",))
    svg = (tmp_path / "swimmer_small_mhe.svg").read_text()
    assert "(b) swimming efficiency" in svg and "(c)" not in svg


def test_the_command_line_routes_mhe_csvs_to_the_mhe_figure(tmp_path):
    (tmp_path / "runs").mkdir()
    write_mhe_csvs(tmp_path / "runs")
    out = tmp_path / "figures"
    done = subprocess.run([sys.executable, "-m", "diffmpc.plots", str(tmp_path / "runs"),
                           "--out", str(out)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == ["swimmer_small_mhe.png",
                                                      "swimmer_small_mhe.svg"]
