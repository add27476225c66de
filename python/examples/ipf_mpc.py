"""The paper's accelerator experiment (Sec. VI) from Python through diffmpc's ctypes module.

Each step t: measure the true IPF beamline's 8 beam sizes at the applied quadrupole setpoints u_t,
add the record, re-estimate the incoming beam theta = (sigma_x, sigma_px, sigma_y, sigma_py) over all
records so far, and solve the static-horizon MPC from u_t for u_{t+1}. Run with the paper's solvers
(projected Adam, Adam estimation) and with diffmpc's (quasi-Newton SQP with a hard 13.9 mm limit
and a terminal tracking weight, Levenberg-Marquardt). Prints both trajectories of sigma_D side by
side and their quality (the table of examples/ipf_closed_loop.rs and c_examples/ipf_mpc.c). Writes the same CSV files as c_examples/ipf_mpc.c and, when matplotlib is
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
    reference = [TARGET_MM * 1e-3] * 2
    track = {"type": "track", "outputs": [6, 7], "reference": reference, "weight": 1.0}
    smooth = {"type": "smooth", "weight": 1e-4}
    if not hard:
        return {"output_scale": 1000.0, "terms": [
            track, smooth,
            {"type": "soft_upper", "outputs": "all", "bound": LIMIT_MM * 1e-3, "weight": 1.0}]}
    # diffmpc's variant: the limit as a hard constraint with a 0.1 mm margin, and the end of the
    # horizon weighted as well as every stage. With the stage costs alone the plan spends its first
    # stages on the constraint and sigma_D dips to 3 mm (sigma_x, step 2) before it settles; the
    # terminal weight lands sigma_D on 10 mm at the first step and keeps it there.
    return {"output_scale": 1000.0, "terms": [
        track,
        {"type": "terminal", "outputs": [6, 7], "reference": reference, "weight": 4.0},
        smooth,
        {"type": "hard_upper", "outputs": "all", "bound": 13.9e-3}]}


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


def quality(run: dict) -> dict:
    """How sigma_D = (sx_d, sy_d) travels to 10 mm (as `quality` in examples/ipf_closed_loop.rs):
    the integrated |sigma_D - 10 mm| over steps and both sizes, the worst overshoot (a move past
    10 mm to the far side from where that size started), the first step from which both stay
    within 0.5 mm (-1: never) and the largest of all 8 sizes from step 2 on, all in mm."""
    y = run["y_mm"]
    error = y[:, 6:8] - TARGET_MM
    side = np.sign(error[0])
    crossed = error * side < 0
    within = np.all(np.abs(error) <= 0.5, axis=1)
    settle = next((t for t in range(len(within)) if within[t:].all()), -1)
    return {"integrated_mm": float(np.abs(error).sum()),
            "worst_overshoot_mm": float(np.abs(error[crossed]).max()) if crossed.any() else 0.0,
            "settle_step": settle,
            "max_size_from_step_2_mm": float(y[2:].max()) if len(y) > 2 else 0.0}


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
    try:
        from diffmpc import plots
        plots.ipf_quality_figure({f"{name} solvers": os.path.join(args.out, f"ipf_{name}_python.csv")
                                  for name in VARIANTS}, os.path.join(args.out, "ipf_quality"))
    except ImportError:  # matplotlib missing: CSV only
        pass
    for name, run in runs.items():
        print(f"\n== {name} ==")
        for t in range(args.steps):
            print(f"{t:3d} sizes [mm] {np.array2string(run['y_mm'][t], precision=2)} "
                  f"theta err {run['theta_error'][t]:.2e} MPC {run['mpc_loss'][t]:.3e} "
                  f"est {run['estimation_loss'][t]:.3e} {run['time_ms'][t]:.2f} ms")
    print(f"\n{'':34s} {'paper':>10s} {'diffmpc':>10s}")
    print(f"{'first step with all sizes < 14 mm':34s} "
          f"{first_feasible_step(runs['paper']):10d} {first_feasible_step(runs['diffmpc']):10d}")
    err = {k: np.max(np.abs(r["y_mm"][-1, 6:] - TARGET_MM)) for k, r in runs.items()}
    print(f"{'final max |sigma_d - 10 mm| [mm]':34s} {err['paper']:10.3e} {err['diffmpc']:10.3e}")
    print("\n== sigma_D = (sx_d, sy_d) per step [mm] ==")
    print(f"step | {'paper':>15s} | {'diffmpc':>15s}")
    for t in range(args.steps):
        print(f"{t:4d} | " + " | ".join(f"{r['y_mm'][t, 6]:7.3f} {r['y_mm'][t, 7]:7.3f}"
                                         for r in runs.values()))
    print(f"\n{'solvers':8s} | integrated |sigma_D - 10| [mm] | worst overshoot [mm] | "
          f"settled (0.5 mm) from step | max size from step 2 [mm]")
    for name, run in runs.items():
        q = quality(run)
        print(f"{name:8s} | {q['integrated_mm']:30.3f} | {q['worst_overshoot_mm']:20.3f} | "
              f"{q['settle_step']:26d} | {q['max_size_from_step_2_mm']:25.3f}")


if __name__ == "__main__":
    main()
