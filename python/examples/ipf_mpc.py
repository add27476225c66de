"""The paper's accelerator experiment (Sec. VI) from Python through diffmpc's ctypes module.

Each step t: measure the true IPF beamline's 8 beam sizes at the applied quadrupole setpoints u_t,
add the record, re-estimate the incoming beam theta = (sigma_x, sigma_px, sigma_y, sigma_py) over all
records so far, and solve the static-horizon MPC from u_t for u_{t+1}. Run with the paper's solvers
(projected Adam, Adam estimation) and with diffmpc's (quasi-Newton SQP with a hard 13.9 mm limit,
Levenberg-Marquardt). Writes the same CSV files as c_examples/ipf_mpc.c and, when matplotlib is
installed, the paper's two figures per variant (PNG and SVG, diffmpc.plots).

    pip install .            # once, from the repository root
    python python/examples/ipf_mpc.py [--steps 11] [--out DIR]
"""
import argparse
import csv
import os
import time

import numpy as np

import diffmpc

THETA_TRUE = np.array([0.005, 0.001, 0.0045, 0.0009])
THETA_GUESS = np.array([0.0065, 0.0007, 0.003375, 0.00126])
THETA_MIN = np.array([1e-4, 1e-5, 1e-4, 1e-5])
THETA_MAX = np.array([0.05, 0.01, 0.05, 0.01])
LIMIT_MM, TARGET_MM = 14.0, 10.0


def objective(hard: bool) -> dict:
    # References and bounds are in the plant's units (m); output_scale only makes the loss read in mm.
    limit = ({"type": "hard_upper", "outputs": "all", "bound": 13.9e-3} if hard else
             {"type": "soft_upper", "outputs": "all", "bound": LIMIT_MM * 1e-3, "weight": 1.0})
    return {"output_scale": 1000.0, "terms": [
        {"type": "track", "outputs": [6, 7], "reference": [TARGET_MM * 1e-3] * 2, "weight": 1.0},
        {"type": "smooth", "weight": 1e-4}, limit]}


VARIANTS = {
    "paper": dict(mpc={"solver": "projected_adam", "max_iterations": 50, "learning_rate": 1e-2},
                  estimator={"solver": "adam", "max_iterations": 50, "learning_rate": 1e-3},
                  hard=False),
    "diffmpc": dict(mpc={"solver": "projected_quasi_newton", "max_iterations": 100,
                         "learning_rate": 1e-2},
                    estimator={"solver": "levenberg_marquardt", "max_iterations": 20},
                    hard=True),
}


def run_loop(variant: str, steps: int = 11) -> dict:
    v = VARIANTS[variant]
    truth = diffmpc.Plant.default("ipf")
    model = diffmpc.Plant.default("ipf")
    mpc = diffmpc.Mpc(model, objective(v["hard"]), {"horizon": 5, **v["mpc"]})
    mpc.set_bounds(np.full(7, -4.0), np.full(7, 4.0), np.full(7, 0.1))
    est = diffmpc.Estimator(model, {"window": 0, "output_scale": 1000.0, **v["estimator"]})
    est.set_bounds(THETA_MIN, THETA_MAX)
    est.set_reparameterization([("scale", c) for c in THETA_GUESS])
    u, theta = truth.nominal_input(), THETA_GUESS.copy()
    rows = {k: [] for k in ("u", "y_mm", "theta", "theta_error", "mpc_loss", "estimation_loss",
                            "time_ms", "mpc_history", "estimation_history")}
    for _ in range(steps):
        start = time.perf_counter()
        y = truth.step(u, THETA_TRUE)
        est.push(None, u, y)
        theta, est_info = est.estimate(theta)
        u_next, mpc_info = mpc.solve(None, theta, u)
        rows["time_ms"].append(1e3 * (time.perf_counter() - start))
        rows["u"].append(u.copy())
        rows["y_mm"].append(1e3 * y)
        rows["theta"].append(theta.copy())
        rows["theta_error"].append(float(np.max(np.abs(theta / THETA_TRUE - 1))))
        rows["mpc_loss"].append(mpc_info.final_loss)
        rows["estimation_loss"].append(est_info.final_loss)
        rows["mpc_history"].append(mpc.loss_history)
        rows["estimation_history"].append(est.loss_history)
        u = u_next
    for handle in (est, mpc, model, truth):
        handle.close()
    return {k: (np.array(val) if k not in ("mpc_history", "estimation_history") else val)
            for k, val in rows.items()}


def first_feasible_step(run: dict) -> int:
    ok = np.all(run["y_mm"] < LIMIT_MM, axis=1)
    for t in range(len(ok)):
        if ok[t:].all():
            return t
    return -1


SIZE_NAMES = ["sx_a", "sy_a", "sx_b", "sy_b", "sx_c", "sy_c", "sx_d", "sy_d"]


def write_outputs(run: dict, variant: str, out: str) -> list:
    """ipf_<variant>_python.csv and its _loss_history.csv (the columns of c_examples/ipf_mpc.c),
    and the figures drawn from them when matplotlib is installed (the paths written)."""
    os.makedirs(out, exist_ok=True)
    stem = os.path.join(out, f"ipf_{variant}_python")
    with open(stem + ".csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["step"] + [f"u_Q{j + 1}" for j in range(7)] + [f"{n}_mm" for n in SIZE_NAMES]
                   + ["sigma_x", "sigma_px", "sigma_y", "sigma_py", "theta_rel_error",
                      "mpc_loss", "estimation_loss", "time_ms"])
        for t in range(len(run["u"])):
            w.writerow([t, *run["u"][t], *run["y_mm"][t], *run["theta"][t], run["theta_error"][t],
                        run["mpc_loss"][t], run["estimation_loss"][t], run["time_ms"][t]])
    with open(stem + "_loss_history.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["problem", "step", "iteration", "loss"])
        for t in range(len(run["u"])):
            for problem in ("mpc", "estimation"):
                for k, loss in enumerate(run[f"{problem}_history"][t]):
                    w.writerow([problem, t, k, repr(float(loss))])
    written = [stem + ".csv", stem + "_loss_history.csv"]
    try:
        from diffmpc import plots
    except ImportError:  # matplotlib missing: CSV only
        return written
    return written + [str(p) for p in plots.ipf_figures(stem + ".csv")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=11)
    parser.add_argument("--out", default=".")
    args = parser.parse_args()
    runs = {name: run_loop(name, args.steps) for name in VARIANTS}
    for name, run in runs.items():
        write_outputs(run, name, args.out)
        print(f"\n== {name} ==")
        for t in range(args.steps):
            print(f"{t:3d} sizes [mm] {np.array2string(run['y_mm'][t], precision=2)} "
                  f"theta err {run['theta_error'][t]:.2e} MPC {run['mpc_loss'][t]:.3e} "
                  f"est {run['estimation_loss'][t]:.3e} {run['time_ms'][t]:.2f} ms")
    print(f"\n{'':34s} {'paper':>10s} {'diffmpc':>10s}")
    print(f"{'first step with all sizes < 14 mm':34s} "
          f"{first_feasible_step(runs['paper']):10d} {first_feasible_step(runs['diffmpc']):10d}")
    err = {k: np.max(np.abs(r["y_mm"][-1, 6:] - TARGET_MM)) for k, r in runs.items()}
    print(f"{'final max |sigma_d - 10 mm| [mm]':34s} {err['paper']:10.4f} {err['diffmpc']:10.4f}")


if __name__ == "__main__":
    main()
