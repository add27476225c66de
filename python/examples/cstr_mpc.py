"""A continuous stirred-tank reactor as a user-defined plant (issue 16), from Python: the step and
its hand-written VJP in numpy, checked with the library's gradient checker, then a closed loop in
which MPC drives the reactor to a set point under input bounds and rate limits while the
estimator learns the unknown heat-transfer coefficient from noisy measurements, and a linear
constraint that couples state and input (the paper's eq. 5e) keeps the jacket's temperature
difference T - T_c at most 28 K (the wall's thermal stress): unconstrained, the transient reaches
about 29.8 K.

The same plant as c_examples/user_plant.c (which adds the same limit as a C constraint callback;
here it is the objective's JSON ``constraints`` entry). The reactor starts in its steady state at a coolant
temperature of 290 K (C_A = 941 mol/m^3); the set point, 900 mol/m^3, needs about 295 K, close
to the fold above which the true reactor ignites (about 299 K) -- and the model believes in a
better heat exchanger than the true one until the estimator has corrected UA. The classic exothermic A -> B reactor (Seborg et al.),
in SI units:

    dC_A/dt = q/V (C_Af - C_A) - k(T) C_A
    dT/dt   = q/V (T_f - T) + (-dH)/(rho c_p) k(T) C_A + UA/(V rho c_p) (T_c - T)
    k(T)    = k0 exp(-E/(R T))

state x = (C_A [mol/m^3], T [K]), input u = T_c (coolant temperature, K), theta = UA (W/K, the
heat-transfer coefficient: fouling lowers it), measurement y = x at the end of the step. One
control step is 6 s, integrated by 10 explicit Euler sub-steps (the VJP reverses those).

    python python/examples/cstr_mpc.py [--steps 60]
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
import diffmpc  # noqa: E402
from diffmpc import CallbackPlant, check_gradient  # noqa: E402

FLOW = 100e-3 / 60.0        # q, m^3/s (100 L/min)
VOLUME = 0.1                # V, m^3
FEED_CONCENTRATION = 1000.0  # C_Af, mol/m^3
FEED_TEMPERATURE = 350.0    # T_f, K
DENSITY = 1000.0            # rho, kg/m^3
HEAT_CAPACITY = 239.0       # c_p, J/(kg K)
REACTION_ENTHALPY = -5.0e4  # dH, J/mol
ACTIVATION_TEMPERATURE = 8750.0  # E/R, K
RATE_CONSTANT = 7.2e10 / 60.0    # k0, 1/s
CONTROL_STEP_S = 6.0
SUBSTEPS = 10

UA_NOMINAL = 5.0e4 / 60.0   # W/K: the design value the model starts from
UA_TRUE = 750.0             # W/K: the fouled exchanger the "true" reactor has
SET_POINT = 900.0           # C_A, mol/m^3 (from the 941 mol/m^3 the reactor starts at)
DT_MAX = 28.0               # K: the largest T - T_c the jacket allows


def derivative(x, coolant, ua):
    """f(x, u; theta) and its partial derivatives (Jacobian in x, d/du, d/dtheta), in plain
    floats: for a two-state ODE, numpy's per-array overhead would cost more than the arithmetic."""
    concentration, temperature = x
    k = RATE_CONSTANT * math.exp(-ACTIVATION_TEMPERATURE / temperature)
    dk_dt = k * ACTIVATION_TEMPERATURE / temperature**2
    a = FLOW / VOLUME
    b = -REACTION_ENTHALPY / (DENSITY * HEAT_CAPACITY)
    c = 1.0 / (VOLUME * DENSITY * HEAT_CAPACITY)
    f = (a * (FEED_CONCENTRATION - concentration) - k * concentration,
         a * (FEED_TEMPERATURE - temperature) + b * k * concentration
         + c * ua * (coolant - temperature))
    jacobian = ((-a - k, -dk_dt * concentration),
                (b * k, -a + b * dk_dt * concentration - c * ua))
    return f, jacobian, (0.0, c * ua), (0.0, c * (coolant - temperature))


def substates(x, coolant, ua):
    """The sub-step states x_0 .. x_M of one control step, as (C_A, T) pairs."""
    h = CONTROL_STEP_S / SUBSTEPS
    states = [(float(x[0]), float(x[1]))]
    for _ in range(SUBSTEPS):
        (f0, f1), *_ = derivative(states[-1], coolant, ua)
        states.append((states[-1][0] + h * f0, states[-1][1] + h * f1))
    return states


def step(x, u, theta):
    x_next = np.array(substates(x, u[0], theta[0])[-1])
    return x_next, x_next


def step_vjp(x, u, theta, x_next_bar, y_bar):
    """Reverse of the Euler sub-steps x_{j+1} = x_j + h f(x_j): g_j = g_{j+1} + h J_jᵀ g_{j+1}."""
    h = CONTROL_STEP_S / SUBSTEPS
    coolant, ua = float(u[0]), float(theta[0])
    states = substates(x, coolant, ua)
    g0, g1 = (float(v) for v in x_next_bar + y_bar)  # y is x_next
    u_bar = 0.0
    theta_bar = 0.0
    for state in reversed(states[:-1]):
        _, ((j00, j01), (j10, j11)), df_du, df_dtheta = derivative(state, coolant, ua)
        u_bar += h * (df_du[0] * g0 + df_du[1] * g1)
        theta_bar += h * (df_dtheta[0] * g0 + df_dtheta[1] * g1)
        g0, g1 = g0 + h * (j00 * g0 + j10 * g1), g1 + h * (j01 * g0 + j11 * g1)
    return np.array([g0, g1]), [u_bar], [theta_bar]


def make_plant(initial_state=(941.01, 315.09)) -> CallbackPlant:
    return CallbackPlant(
        nx=2, nu=1, ny=2, ntheta=1, step=step, step_vjp=step_vjp,
        nominal_input=[290.0], nominal_theta=[UA_NOMINAL], initial_state=initial_state,
        input_names=["coolant temperature (K)"],
        output_names=["concentration (mol/m^3)", "temperature (K)"],
        parameter_names=["UA (W/K)"],
        state_names=["concentration C_A (mol/m^3)", "temperature T (K)"])


def run(steps: int = 60, seed: int = 3, quiet: bool = False) -> dict:
    plant = make_plant()
    check = check_gradient(plant, steps=20)
    if not quiet:
        print(f"gradient check (worst relative errors): u {check['u']:.1e}, "
              f"theta {check['theta']:.1e}, x0 {check['x0']:.1e}")
    truth = plant.clone()
    # Track C_A (mol/m^3) over the horizon; a coolant move of 1 K costs as much as 1 mol/m^3 of
    # tracking error.
    # T_{k+1} - T_c,k <= DT_MAX at every stage: a_y . y_k + a_u . u_k <= upper, plant units (K).
    mpc = diffmpc.Mpc(plant, {
        "terms": [{"type": "track", "outputs": [0], "reference": [SET_POINT], "weight": 1.0},
                  {"type": "smooth", "weight": 1.0}],
        "constraints": [{"a_y": [0.0, 1.0], "a_u": [-1.0], "upper": DT_MAX}]},
        {"horizon": 10, "solver": "projected_quasi_newton", "max_iterations": 30})
    mpc.set_bounds([280.0], [305.0], [1.0])
    estimator = diffmpc.Estimator(plant, {"solver": "levenberg_marquardt", "window": 0,
                                          "max_iterations": 20})
    estimator.set_bounds([300.0], [1500.0])
    rng = np.random.default_rng(seed)
    noise = np.array([1.0, 0.05])  # sensor noise, mol/m^3 and K
    theta_hat = plant.nominal_theta()
    u_prev = plant.nominal_input()
    x_hat = truth.state + noise * rng.standard_normal(2)
    history = []
    worst_violation = 0.0
    for t in range(steps):
        u, info = mpc.solve(x_hat, theta_hat, u_prev)
        worst_violation = max(worst_violation, info.max_constraint_violation)
        y = truth.step(u, [UA_TRUE]) + noise * rng.standard_normal(2)
        estimator.push(x_hat, u, y)
        theta_hat, _ = estimator.estimate(theta_hat)
        history.append((t, u[0], y[0], y[1], theta_hat[0]))
        if not quiet and (t % 10 == 0 or t == steps - 1):
            print(f"t = {t:3d}: T_c = {u[0]:7.2f} K, C_A = {y[0]:7.2f} mol/m^3, "
                  f"T = {y[1]:6.2f} K, UA-hat = {theta_hat[0]:7.2f} W/K")
        x_hat, u_prev = y, u
    return {"check": check, "history": np.array(history), "state": truth.state,
            "theta_hat": float(theta_hat[0]), "worst_violation": worst_violation}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60)
    args = parser.parse_args()
    result = run(args.steps)
    concentration = result["state"][0]
    theta_error = abs(result["theta_hat"] - UA_TRUE) / UA_TRUE
    history = result["history"]
    difference = float(np.max(history[:, 3] - history[:, 1]))  # measured T - T_c
    print(f"final C_A = {concentration:.2f} mol/m^3 (set point {SET_POINT}), "
          f"UA-hat error {100 * theta_error:.2f} %, largest T - T_c {difference:.2f} K (limit "
          f"{DT_MAX} K), largest predicted violation {result['worst_violation']:.1e} K")
    # The predictions meet the limit to the solver's tolerance; the measured difference may
    # exceed it a little while UA is being learnt and through sensor noise.
    ok = (result["check"]["max"] <= 1e-7 and abs(concentration - SET_POINT) < 0.01 * SET_POINT
          and theta_error < 0.01 and result["worst_violation"] <= 1e-6
          and difference <= DT_MAX + 0.5)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
