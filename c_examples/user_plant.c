/* Bring your own plant: a continuous stirred-tank reactor written here, in C, as diffmpc
 * callbacks -- its step and a hand-written reverse-mode rule (VJP) -- checked with
 * dmpc_plant_check_gradient, then controlled by MPC under input bounds and rate limits while the
 * estimator learns the unknown heat-transfer coefficient from noisy measurements, and a
 * constraint callback keeps the jacket's temperature difference in limits.
 *
 * The classic exothermic A -> B reactor (Seborg et al.), in SI units:
 *
 *   dC_A/dt = q/V (C_Af - C_A) - k(T) C_A
 *   dT/dt   = q/V (T_f - T) + (-dH)/(rho c_p) k(T) C_A + UA/(V rho c_p) (T_c - T)
 *   k(T)    = k0 exp(-E/(R T))
 *
 * state x = (C_A [mol/m^3], T [K]); input u = T_c, the coolant temperature [K]; theta = UA, the
 * heat-transfer coefficient [W/K] (fouling lowers it); measurement y = x at the end of the step.
 * One control step is 6 s, integrated with 10 explicit Euler sub-steps; the VJP reverses them.
 *
 * The reactor starts in its steady state at T_c = 290 K (C_A = 941 mol/m^3). The set point,
 * C_A = 900 mol/m^3, needs T_c of about 295 K, close to the fold above which the true reactor
 * ignites (about 299 K), and the model starts out believing in a cleaner heat exchanger
 * (UA = 833 W/K) than the true one (750 W/K) until the estimator has corrected it.
 * The jacket may not run more than DT_MAX = 28 K colder than the reactor (T - T_c <= 28 K: the
 * wall's thermal stress): a constraint g(x, u) <= 0 that couples the predicted state and the
 * input, the paper's eq. 5e, added to the MPC as a callback with its VJP
 * (dmpc_mpc_add_constraint). Unconstrained, its transient reaches a measured T - T_c of 29.8 K; with it, 28.1 K.
 * The same plant in Python: python/examples/cstr_mpc.py.
 *
 * Exits non-zero unless the gradient check passes (<= 1e-7), C_A ends within 1 % of the set
 * point, the estimate of UA within 1 % of the truth, every solve meets the temperature-difference
 * limit on its predictions (violation <= 1e-6 K) and the measured T - T_c stays within
 * DT_MAX + 0.5 K (the model's UA is still being learnt and the sensors are noisy). */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "common.h"

/* ---- the physics: known parameters (phi) and the right-hand side ---------------------------- */

typedef struct {
  double flow_m3_s;          /* q */
  double volume_m3;          /* V */
  double feed_concentration; /* C_Af, mol/m^3 */
  double feed_temperature;   /* T_f, K */
  double density;            /* rho, kg/m^3 */
  double heat_capacity;      /* c_p, J/(kg K) */
  double reaction_enthalpy;  /* dH, J/mol (negative: exothermic) */
  double activation_temperature; /* E/R, K */
  double rate_constant;      /* k0, 1/s */
  double control_step_s;
  int substeps;
} Reactor;

static const Reactor REACTOR = {
    .flow_m3_s = 100e-3 / 60.0,
    .volume_m3 = 0.1,
    .feed_concentration = 1000.0,
    .feed_temperature = 350.0,
    .density = 1000.0,
    .heat_capacity = 239.0,
    .reaction_enthalpy = -5.0e4,
    .activation_temperature = 8750.0,
    .rate_constant = 7.2e10 / 60.0,
    .control_step_s = 6.0,
    .substeps = 10,
};

#define MAX_SUBSTEPS 64
#define UA_NOMINAL (5.0e4 / 60.0) /* W/K: the design value */
#define UA_TRUE 750.0             /* W/K: the fouled exchanger of the "true" reactor */
#define SET_POINT 900.0           /* C_A, mol/m^3 */
#define DT_MAX 28.0               /* K: the largest T - T_c the jacket allows */

/* f(x, T_c; UA) and, when jac != NULL, its partial derivatives: jac = df/dx (row-major 2x2),
 * df_du = df/dT_c, df_dtheta = df/dUA. */
static void rhs(const Reactor *r, const double x[2], double coolant, double ua, double f[2],
                double jac[4], double df_du[2], double df_dtheta[2]) {
  const double concentration = x[0], temperature = x[1];
  const double k = r->rate_constant * exp(-r->activation_temperature / temperature);
  const double dk_dT = k * r->activation_temperature / (temperature * temperature);
  const double a = r->flow_m3_s / r->volume_m3;
  const double b = -r->reaction_enthalpy / (r->density * r->heat_capacity);
  const double c = 1.0 / (r->volume_m3 * r->density * r->heat_capacity);
  f[0] = a * (r->feed_concentration - concentration) - k * concentration;
  f[1] = a * (r->feed_temperature - temperature) + b * k * concentration +
         c * ua * (coolant - temperature);
  if (jac != NULL) {
    jac[0] = -a - k;
    jac[1] = -dk_dT * concentration;
    jac[2] = b * k;
    jac[3] = -a + b * dk_dT * concentration - c * ua;
    df_du[0] = 0.0;
    df_du[1] = c * ua;
    df_dtheta[0] = 0.0;
    df_dtheta[1] = c * (coolant - temperature);
  }
}

/* The sub-step states x_0 .. x_M of one control step (Euler: x_{j+1} = x_j + h f(x_j)). */
static void substates(const Reactor *r, const double *x, double coolant, double ua,
                      double states[][2]) {
  const double h = r->control_step_s / r->substeps;
  states[0][0] = x[0];
  states[0][1] = x[1];
  for (int j = 0; j < r->substeps; ++j) {
    double f[2];
    rhs(r, states[j], coolant, ua, f, NULL, NULL, NULL);
    states[j + 1][0] = states[j][0] + h * f[0];
    states[j + 1][1] = states[j][1] + h * f[1];
  }
}

/* ---- the callbacks ------------------------------------------------------------------------- */

static int reactor_step(const double *x, const double *u, const double *theta, double *x_next,
                        double *y, void *user_data) {
  const Reactor *r = user_data;
  double states[MAX_SUBSTEPS + 1][2];
  if (!(x[1] > 0.0)) {
    dmpc_callback_error("temperature must be positive (kelvin)");
    return 1;
  }
  substates(r, x, u[0], theta[0], states);
  for (int i = 0; i < 2; ++i) x_next[i] = y[i] = states[r->substeps][i];
  return 0;
}

/* Reverse of the sub-steps: with g = x-bar_{j+1}, x-bar_j = g + h J_j^T g, u-bar += h df/du . g,
 * UA-bar += h df/dUA . g (J_j, df/du, df/dUA at x_j). y is x_next, so both cotangents add. */
static int reactor_step_vjp(const double *x, const double *u, const double *theta,
                            const double *x_next_bar, const double *y_bar, double *x_bar,
                            double *u_bar, double *theta_bar, void *user_data) {
  const Reactor *r = user_data;
  const double h = r->control_step_s / r->substeps;
  double states[MAX_SUBSTEPS + 1][2];
  substates(r, x, u[0], theta[0], states);
  double g[2] = {x_next_bar[0] + y_bar[0], x_next_bar[1] + y_bar[1]};
  double coolant_bar = 0.0, ua_bar = 0.0;
  for (int j = r->substeps - 1; j >= 0; --j) {
    double f[2], jac[4], df_du[2], df_dtheta[2];
    rhs(r, states[j], u[0], theta[0], f, jac, df_du, df_dtheta);
    coolant_bar += h * (df_du[0] * g[0] + df_du[1] * g[1]);
    ua_bar += h * (df_dtheta[0] * g[0] + df_dtheta[1] * g[1]);
    const double g0 = g[0] + h * (jac[0] * g[0] + jac[2] * g[1]);
    const double g1 = g[1] + h * (jac[1] * g[0] + jac[3] * g[1]);
    g[0] = g0;
    g[1] = g1;
  }
  x_bar[0] = g[0];
  x_bar[1] = g[1];
  u_bar[0] = coolant_bar;
  theta_bar[0] = ua_bar;
  return 0;
}

static DmpcPlant *create_reactor(void) {
  static const char *inputs[] = {"coolant temperature T_c (K)"};
  static const char *outputs[] = {"concentration C_A (mol/m^3)", "temperature T (K)"};
  static const char *parameters[] = {"heat-transfer coefficient UA (W/K)"};
  static const char *states[] = {"concentration C_A (mol/m^3)", "temperature T (K)"};
  const double nominal_input[1] = {290.0};
  const double nominal_theta[1] = {UA_NOMINAL};
  /* The steady state of the true reactor at T_c = 290 K. */
  const double initial_state[2] = {941.01, 315.09};

  DmpcPlantCallbacks callbacks;
  CHECK(dmpc_plant_callbacks_default(&callbacks));
  callbacks.nx = 2;
  callbacks.nu = 1;
  callbacks.ny = 2;
  callbacks.ntheta = 1;
  callbacks.step = reactor_step;
  callbacks.step_vjp = reactor_step_vjp;
  /* REACTOR is read-only: copies may share it, nothing to clone or free. */
  callbacks.user_data = (void *)&REACTOR;
  callbacks.nominal_input = nominal_input;
  callbacks.nominal_theta = nominal_theta;
  callbacks.initial_state = initial_state;
  callbacks.input_names = inputs;
  callbacks.output_names = outputs;
  callbacks.parameter_names = parameters;
  callbacks.state_names = states;
  DmpcPlant *plant = NULL;
  CHECK(dmpc_plant_create_callbacks(&callbacks, &plant));
  return plant;
}

/* ---- the constraint: T_{k+1} - T_c,k <= DT_MAX at every stage k of the horizon ------------- */

/* g_k = y_k[1] - u_k - DT_MAX: y_k is the state at the end of stage k (plant units, kelvin),
 * u_k the coolant temperature applied during it. y holds horizon x 2 values, u horizon x 1. */
static int jacket_limit(const double *y, size_t ny, const double *u, size_t nu, size_t horizon,
                        double *g, size_t m, void *user_data) {
  const double limit = *(const double *)user_data;
  if (ny != 2 * horizon || nu != horizon || m != horizon) {
    dmpc_callback_error("jacket_limit: unexpected dimensions");
    return 1;
  }
  for (size_t k = 0; k < horizon; ++k) g[k] = y[2 * k + 1] - u[k] - limit;
  return 0;
}

/* Its VJP: d(lambda . g)/dy_k[1] = lambda_k, d(lambda . g)/du_k = -lambda_k (y_bar and u_bar
 * arrive zeroed). */
static int jacket_limit_vjp(const double *y, size_t ny, const double *u, size_t nu,
                            size_t horizon, const double *lambda, size_t m, double *y_bar,
                            double *u_bar, void *user_data) {
  (void)y, (void)u, (void)ny, (void)nu, (void)m, (void)user_data;
  for (size_t k = 0; k < horizon; ++k) {
    y_bar[2 * k + 1] = lambda[k];
    u_bar[k] = -lambda[k];
  }
  return 0;
}

/* ---- sensor noise: a small deterministic Gaussian generator (xorshift64* + Box-Muller) ------ */

static uint64_t rng_state = 0x9e3779b97f4a7c15ULL;

static double uniform01(void) {
  rng_state ^= rng_state >> 12;
  rng_state ^= rng_state << 25;
  rng_state ^= rng_state >> 27;
  return ((rng_state * 0x2545f4914f6cdd1dULL) >> 11) * (1.0 / 9007199254740992.0);
}

static double gaussian(void) {
  const double u1 = fmax(uniform01(), 1e-300), u2 = uniform01();
  return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}

/* ---- the example ----------------------------------------------------------------------------- */

static int check_gradient(const DmpcPlant *plant) {
  DmpcGradientCheck check = {.struct_size = sizeof(DmpcGradientCheck)};
  /* 20 steps from the initial state at the nominal input and theta. */
  CHECK(dmpc_plant_check_gradient(plant, NULL, 0, NULL, 0, NULL, 0, 20, 1, &check));
  printf("gradient check over 20 steps (worst relative error, %zu random directions):\n"
         "  u %.1e, theta %.1e, x0 %.1e\n",
         check.directions, check.u_error, check.theta_error, check.x0_error);
  if (!(check.max_error <= 1e-7)) {
    fprintf(stderr, "the hand-written VJP disagrees with the rollout: %.3e\n", check.max_error);
    return 1;
  }
  return 0;
}

/* Track C_A (mol/m^3) over the horizon; a coolant move of 1 K costs as much as 1 mol/m^3 of
 * tracking error. */
static const char *OBJECTIVE =
    "{\"terms\": [{\"type\": \"track\", \"outputs\": [0], \"reference\": [900.0], \"weight\": 1.0},"
    "           {\"type\": \"smooth\", \"weight\": 1.0}]}";

static int closed_loop(const DmpcPlant *model, int steps, int quiet) {
  DmpcPlant *truth = NULL;
  CHECK(dmpc_plant_clone(model, &truth));

  DmpcMpcOptions mpc_options;
  CHECK(dmpc_mpc_options_default(&mpc_options));
  mpc_options.horizon = 10;
  mpc_options.solver = DMPC_MPC_PROJECTED_QUASI_NEWTON;
  mpc_options.max_iterations = 30;
  DmpcMpc *mpc = NULL;
  CHECK(dmpc_mpc_create(model, &mpc_options, OBJECTIVE, &mpc));
  /* Coolant between 280 and 305 K, changing by at most 1 K per 6 s step. */
  const double u_min[1] = {280.0}, u_max[1] = {305.0}, du_max[1] = {1.0};
  CHECK(dmpc_mpc_set_bounds(mpc, u_min, u_max, 1, du_max, 1));
  static const double jacket_dt_max = DT_MAX;
  CHECK(dmpc_mpc_add_constraint(mpc, jacket_limit, jacket_limit_vjp, mpc_options.horizon,
                                (void *)&jacket_dt_max));

  DmpcEstimatorOptions estimator_options;
  CHECK(dmpc_estimator_options_default(&estimator_options));
  estimator_options.solver = DMPC_ESTIMATOR_LEVENBERG_MARQUARDT;
  estimator_options.window = 0; /* every record so far */
  estimator_options.max_iterations = 20;
  DmpcEstimator *estimator = NULL;
  CHECK(dmpc_estimator_create(model, &estimator_options, &estimator));
  const double theta_min[1] = {300.0}, theta_max[1] = {1500.0};
  CHECK(dmpc_estimator_set_bounds(estimator, theta_min, theta_max, 1));

  const double noise[2] = {1.0, 0.05}; /* sensor noise: mol/m^3, K */
  const double theta_true[1] = {UA_TRUE};
  double theta_hat[1], u_prev[1], x[2], x_hat[2], y[2];
  CHECK(dmpc_plant_nominal_theta(model, theta_hat, 1));
  CHECK(dmpc_plant_nominal_input(model, u_prev, 1));
  CHECK(dmpc_plant_get_state(truth, x, 2));
  for (int i = 0; i < 2; ++i) x_hat[i] = x[i] + noise[i] * gaussian();
  double worst_violation = 0.0, worst_difference = -INFINITY;
  for (int t = 0; t < steps; ++t) {
    double u[1];
    DmpcSolveInfo info = {.struct_size = sizeof(DmpcSolveInfo)};
    CHECK(dmpc_mpc_solve(mpc, x_hat, 2, theta_hat, 1, u_prev, 1, u, 1, &info));
    worst_violation = fmax(worst_violation, info.max_constraint_violation);
    CHECK(dmpc_plant_step(truth, u, 1, theta_true, 1, y, 2));
    worst_difference = fmax(worst_difference, y[1] - u[0]);
    for (int i = 0; i < 2; ++i) y[i] += noise[i] * gaussian();
    CHECK(dmpc_estimator_push(estimator, x_hat, 2, u, 1, y, 2));
    DmpcSolveInfo estimate_info = {.struct_size = sizeof(DmpcSolveInfo)};
    CHECK(dmpc_estimate_theta(estimator, theta_hat, 1, &estimate_info));
    if (!quiet && (t % 10 == 0 || t == steps - 1))
      printf("  t = %3d (%5.0f s): T_c = %6.2f K, C_A = %7.2f mol/m^3, T = %6.2f K, "
             "UA-hat = %7.2f W/K\n",
             t, (t + 1) * REACTOR.control_step_s, u[0], y[0], y[1], theta_hat[0]);
    memcpy(x_hat, y, sizeof x_hat);
    u_prev[0] = u[0];
  }
  CHECK(dmpc_plant_get_state(truth, x, 2));
  const double theta_error = fabs(theta_hat[0] - UA_TRUE) / UA_TRUE;
  printf("after %d steps: C_A = %.2f mol/m^3 (set point %.0f), UA-hat = %.2f W/K (true %.0f, "
         "error %.2f %%)\n",
         steps, x[0], SET_POINT, theta_hat[0], UA_TRUE, 100.0 * theta_error);
  printf("jacket: largest T - T_c measured %.2f K (limit %.1f K), largest predicted violation "
         "%.1e K\n",
         worst_difference, DT_MAX, worst_violation);
  int failures = 0;
  if (!(worst_violation <= 1e-6)) {
    fprintf(stderr, "a solve left its T - T_c limit violated by %.3e K\n", worst_violation);
    ++failures;
  }
  if (!(worst_difference <= DT_MAX + 0.5)) {
    fprintf(stderr, "the measured T - T_c reached %.3f K (limit %.1f K)\n", worst_difference,
            DT_MAX);
    ++failures;
  }
  if (!(fabs(x[0] - SET_POINT) < 0.01 * SET_POINT)) {
    fprintf(stderr, "C_A = %.3f did not reach the set point %.0f within 1 %%\n", x[0], SET_POINT);
    ++failures;
  }
  if (!(theta_error < 0.01)) {
    fprintf(stderr, "UA-hat = %.3f is not within 1 %% of %.0f\n", theta_hat[0], UA_TRUE);
    ++failures;
  }
  dmpc_mpc_free(mpc);
  dmpc_estimator_free(estimator);
  dmpc_plant_free(truth);
  return failures;
}

int main(int argc, char **argv) {
  int steps = 60, quiet = 0;
  for (int i = 1; i < argc; ++i) {
    if (strcmp(argv[i], "--quiet") == 0) {
      quiet = 1;
    } else if (strcmp(argv[i], "--steps") == 0 && i + 1 < argc) {
      steps = atoi(argv[++i]);
    } else {
      fprintf(stderr, "usage: %s [--steps N] [--quiet]\n", argv[0]);
      return EXIT_FAILURE;
    }
  }
  DmpcPlant *plant = create_reactor();
  int failures = check_gradient(plant) + closed_loop(plant, steps, quiet);
  dmpc_plant_free(plant);
  if (failures != 0) {
    fprintf(stderr, "user_plant: %d check(s) failed\n", failures);
    return EXIT_FAILURE;
  }
  printf("user_plant: all checks passed\n");
  return EXIT_SUCCESS;
}
