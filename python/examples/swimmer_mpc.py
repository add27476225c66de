"""The paper's fluid experiment (Sec. V) from Python through diffmpc's ctypes module.

The true swimmer runs with eta_true = 1e-3; the MPC and the estimator use a model with eta-hat
(theta = log eta), starting from 2 eta_true. Each cycle the MPC takes a few gradient steps on the
4M gait coefficients (pitch a_m, b_m first, heave alpha_m, beta_m after, with the paper's per-input
learning rates) to maximise E = P_thrust / P_osc over the second of two planned periods; both
periods are committed to the true plant and (state, gait, measured powers) is recorded; every M
cycles the estimator steps log eta over the last W records. Writes CSV and, when matplotlib is
installed, the paper's figure (PNG).

    python python/examples/swimmer_mpc.py [--plant swimmer-small] [--cycles 30]
        [--variant paper-adam|paper-backtracking|diffmpc] [--estimate-every 5] [--window 5]
        [--gait-steps 5] [--eta-rate 2.0] [--dt DT] [--out DIR]
"""
import argparse
import csv
import json
import os
import sys
import time

import numpy as np

import diffmpc

ETA_TRUE = 1e-3
EFFICIENCY = {"terms": [{"type": "ratio", "num": 0, "den": 1, "maximize": True}]}
VARIANTS = {
    "paper-adam": ("projected_adam", "gradient_descent"),
    "paper-backtracking": ("adam_backtracking", "gradient_descent"),
    "diffmpc": ("projected_quasi_newton", "levenberg_marquardt"),
}
SMALL_CONFIG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "data",
                            "swimmer", "swimmer_small.json")


def gait_rates(nu: int, pitch: float = 2e-2, heave: float = 4e-3) -> np.ndarray:
    """Pitch coefficients (first half of u) and heave coefficients (second half)."""
    return np.where(np.arange(nu) < nu // 2, pitch, heave)


def make_plant(name: str, dt: float | None) -> diffmpc.Plant:
    if dt is None:
        return diffmpc.Plant.default(name)
    if name != "swimmer-small":
        raise ValueError("--dt is only offered for swimmer-small")
    with open(SMALL_CONFIG) as f:
        config = json.load(f)
    config["dt"] = dt
    return diffmpc.Plant(config)


def run_loop(plant: str = "swimmer-small", cycles: int = 30, variant: str = "paper-adam",
             estimate_every: int = 5, window: int = 5, gait_steps: int = 5,
             eta_rate: float = 2.0, estimator: str | None = None, dt: float | None = None,
             progress: bool = True) -> dict:
    mpc_solver, estimator_solver = VARIANTS[variant]
    truth = make_plant(plant, dt)
    # The progress line names the cycle and the phase (MPC iteration k/N, true plant, estimator);
    # the plant's own progress gives the percentage of each long plant operation.
    phase = ["warm-up"]
    if progress:
        last = [-1]

        def report(fraction: float) -> bool:
            percent = int(100 * fraction)
            if percent // 10 != last[0] // 10 or percent < last[0]:
                print(f"\r  {phase[0]:<44s} {percent:3d}%", end="", file=sys.stderr, flush=True)
            last[0] = percent
            return True
        truth.set_progress(report)
    started = time.perf_counter()
    x = truth.state  # runs the warm-up
    warmup_s = time.perf_counter() - started
    model = truth.clone()
    nu = truth.dims.nu
    mpc = diffmpc.Mpc(model, EFFICIENCY, {"horizon": 1, "solver": mpc_solver,
                                          "max_iterations": gait_steps, "learning_rate": 2e-2,
                                          "tolerance": 0.0})
    if mpc_solver != "projected_quasi_newton":
        mpc.set_learning_rates(gait_rates(nu))
    cycle = [0]

    def mpc_progress(fraction: float) -> bool:
        done = round(fraction * gait_steps)
        phase[0] = f"cycle {cycle[0]}/{cycles}: MPC iteration {min(done + 1, gait_steps)}/{gait_steps}"
        return True
    if progress:
        mpc.set_progress(mpc_progress)
    est = diffmpc.Estimator(model, {"window": window, "capacity": window,
                                    "solver": estimator or estimator_solver,
                                    "max_iterations": 1, "learning_rate": eta_rate,
                                    "tolerance": 0.0})
    theta_true = np.array([np.log(ETA_TRUE)])
    theta_hat = np.array([np.log(2 * ETA_TRUE)])
    u = truth.nominal_input()
    rows = []
    for t in range(cycles):
        t0 = time.perf_counter()
        theta_used = theta_hat.copy()
        cycle[0] = t + 1
        phase[0] = f"cycle {t + 1}/{cycles}: MPC iteration 1/{gait_steps}"
        u, _ = mpc.solve(x, theta_hat, u)
        phase[0] = f"cycle {t + 1}/{cycles}: true plant and prediction"
        y = truth.step(u, theta_true)
        est.push(x, u, y)
        # The model's one-cycle-ahead prediction at the eta-hat the MPC planned with.
        y_pred, _ = model.rollout(u[np.newaxis, :], theta_used, x0=x)
        estimated = (t + 1) % estimate_every == 0
        if estimated:
            phase[0] = f"cycle {t + 1}/{cycles}: estimator, {window} records"
            theta_hat, _ = est.estimate(theta_hat)
        x = truth.state
        residual = np.abs(y_pred[0] - y) / abs(y[1])
        rows.append(dict(cycle=t, E=y[0] / y[1], P_thrust=y[0], P_osc=y[1],
                         eta_hat=float(np.exp(theta_hat[0])),
                         eta_used=float(np.exp(theta_used[0])),
                         residual_thrust=residual[0], residual_osc=residual[1],
                         estimated=int(estimated), time_cycle_s=time.perf_counter() - t0))
        if progress:
            r = rows[-1]
            print(f"\r{t:5d}  E {r['E']:9.5f}  eta-hat {r['eta_hat']:.6e}  "
                  f"|dP|/P_osc {max(residual):.3e}  {r['time_cycle_s']:6.1f} s"
                  + ("  (eta-hat updated)" if estimated else ""), flush=True)
    return {"rows": rows, "warmup_s": warmup_s, "variant": variant}


def write_outputs(run: dict, out: str) -> None:
    os.makedirs(out, exist_ok=True)
    rows = run["rows"]
    path = os.path.join(out, f"swimmer_{run['variant']}_python.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    try:
        from diffmpc import plots
    except ImportError:  # matplotlib missing: CSV only
        return
    plots.swimmer_figure(path)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plant", default="swimmer-small")
    p.add_argument("--cycles", type=int, default=30)
    p.add_argument("--variant", choices=sorted(VARIANTS), default="paper-adam")
    p.add_argument("--estimator", choices=["gradient_descent", "adam", "levenberg_marquardt"])
    p.add_argument("--estimate-every", type=int, default=5)
    p.add_argument("--window", type=int, default=5)
    p.add_argument("--gait-steps", type=int, default=5)
    p.add_argument("--eta-rate", type=float, default=2.0)
    p.add_argument("--dt", type=float)
    p.add_argument("--out", default=".")
    a = p.parse_args()
    run = run_loop(a.plant, a.cycles, a.variant, a.estimate_every, a.window, a.gait_steps,
                   a.eta_rate, a.estimator, a.dt)
    write_outputs(run, a.out)


if __name__ == "__main__":
    main()
