/* The framework on a linear plant, from C: a rollout, its exact gradient (checked against
 * central differences), and a closed loop in which an estimator learns the unknown parameters
 * from the "true" plant's measurements while an MPC tracks a set point with the estimate
 * (the decoupled architecture of the paper, section III-F). Exits non-zero if any of it fails.
 *
 * The plant: x+ = A x + B u, y = C x + D u with theta = (D[0][0], C[0][1]) unknown: a direct
 * feed-through gain and a sensor cross-coupling. One-step records identify both. */
#include <math.h>
#include <string.h>

#include "common.h"

static const char *PLANT =
    "{\"kind\": \"linear\", \"A\": [[0.9, 0.1], [0.0, 0.8]], \"B\": [[0.0], [0.5]],"
    " \"C\": [[1.0, 0.0]], \"D\": [[0.3]], \"x0\": [0.0, 0.0],"
    " \"parameters\": [\"D.0.0\", \"C.0.1\"]}";

/* Track y = 1 over the horizon, penalise input changes lightly. */
static const char *OBJECTIVE =
    "{\"terms\": [{\"type\": \"track\", \"outputs\": [0], \"reference\": [1.0], \"weight\": 1.0},"
    " {\"type\": \"smooth\", \"weight\": 1e-3}]}";

#define STEPS 6

/* L(u, theta) = 0.5 * sum y^2 over a rollout from x0. */
static double half_sum_squares(const DmpcPlant *plant, const double *x0, const double *u,
                               const double *theta) {
  double y[STEPS];
  CHECK(dmpc_rollout(plant, x0, 2, u, STEPS, theta, 2, y, STEPS, NULL, 0));
  double loss = 0.0;
  for (int k = 0; k < STEPS; ++k) loss += 0.5 * y[k] * y[k];
  return loss;
}

static int rollout_and_gradient(const DmpcPlant *plant) {
  DmpcDims dims;
  CHECK(dmpc_plant_dims(plant, &dims));
  printf("plant: nx = %zu, nu = %zu, ny = %zu, ntheta = %zu\n", dims.nx, dims.nu, dims.ny,
         dims.ntheta);
  const double x0[2] = {0.4, -0.3};
  const double u[STEPS] = {0.3, -0.2, 0.5, 0.1, -0.4, 0.25};
  const double theta[2] = {0.35, 0.15};
  double y[STEPS], x_final[2];
  CHECK(dmpc_rollout(plant, x0, 2, u, STEPS, theta, 2, y, STEPS, x_final, 2));
  printf("rollout: y =");
  for (int k = 0; k < STEPS; ++k) printf(" %.6f", y[k]);
  printf("; x_final = (%.6f, %.6f)\n", x_final[0], x_final[1]);

  /* dL/dy = y, so the VJP with y_bar = y is the gradient of L. */
  double u_bar[STEPS], theta_bar[2], x0_bar[2];
  CHECK(dmpc_gradient(plant, x0, 2, u, STEPS, theta, 2, y, STEPS, NULL, 0, u_bar, STEPS,
                      theta_bar, 2, x0_bar, 2));
  printf("gradient: dL/dtheta = (%.9f, %.9f)\n", theta_bar[0], theta_bar[1]);

  /* L is a polynomial of degree 4 in theta: central differences with h = 1e-5 are accurate to
   * ~h^2 * |L'''| ~ 1e-10, far below the 1e-7 tolerance. */
  const double h = 1e-5;
  int failures = 0;
  for (int i = 0; i < 2; ++i) {
    double plus[2] = {theta[0], theta[1]}, minus[2] = {theta[0], theta[1]};
    plus[i] += h;
    minus[i] -= h;
    double fd = (half_sum_squares(plant, x0, u, plus) - half_sum_squares(plant, x0, u, minus)) /
                (2.0 * h);
    double error = fabs(fd - theta_bar[i]) / fmax(1.0, fabs(fd));
    printf("  theta[%d]: adjoint %.9f, central difference %.9f, relative error %.1e\n", i,
           theta_bar[i], fd, error);
    if (!(error < 1e-7)) ++failures;
  }
  for (int k = 0; k < STEPS; ++k) {
    double plus[STEPS], minus[STEPS];
    memcpy(plus, u, sizeof plus);
    memcpy(minus, u, sizeof minus);
    plus[k] += h;
    minus[k] -= h;
    double fd = (half_sum_squares(plant, x0, plus, theta) -
                 half_sum_squares(plant, x0, minus, theta)) / (2.0 * h);
    if (!(fabs(fd - u_bar[k]) / fmax(1.0, fabs(fd)) < 1e-7)) {
      fprintf(stderr, "u_bar[%d] = %.9f but central difference %.9f\n", k, u_bar[k], fd);
      ++failures;
    }
  }
  return failures;
}

static int closed_loop(const DmpcPlant *model) {
  /* The "true" plant is a copy stepped with the true theta; the controller and the estimator
   * only ever see its measurements. */
  const double theta_true[2] = {0.5, 0.2};
  DmpcPlant *truth = NULL;
  CHECK(dmpc_plant_clone(model, &truth));

  DmpcMpcOptions mpc_options;
  CHECK(dmpc_mpc_options_default(&mpc_options));
  mpc_options.horizon = 8;
  mpc_options.solver = DMPC_MPC_PROJECTED_QUASI_NEWTON;
  mpc_options.max_iterations = 40;
  DmpcMpc *mpc = NULL;
  CHECK(dmpc_mpc_create(model, &mpc_options, OBJECTIVE, &mpc));
  const double u_min[1] = {-2.0}, u_max[1] = {2.0}, du_max[1] = {0.5};
  CHECK(dmpc_mpc_set_bounds(mpc, u_min, u_max, 1, du_max, 1));

  DmpcEstimatorOptions estimator_options;
  CHECK(dmpc_estimator_options_default(&estimator_options));
  estimator_options.solver = DMPC_ESTIMATOR_LEVENBERG_MARQUARDT;
  estimator_options.window = 10;
  estimator_options.max_iterations = 20;
  DmpcEstimator *estimator = NULL;
  CHECK(dmpc_estimator_create(model, &estimator_options, &estimator));
  const double theta_min[2] = {0.0, -1.0}, theta_max[2] = {2.0, 1.0};
  CHECK(dmpc_estimator_set_bounds(estimator, theta_min, theta_max, 2));

  double theta_hat[2];
  CHECK(dmpc_plant_nominal_theta(model, theta_hat, 2));
  double u_prev[1] = {0.0}, x[2], y[1] = {0.0};
  DmpcSolveInfo info = {.struct_size = sizeof(DmpcSolveInfo)};
  printf("closed loop (true theta = %.3f, %.3f; model starts at %.3f, %.3f):\n", theta_true[0],
         theta_true[1], theta_hat[0], theta_hat[1]);
  for (int t = 0; t < 25; ++t) {
    CHECK(dmpc_plant_get_state(truth, x, 2));
    double u[1];
    CHECK(dmpc_mpc_solve(mpc, x, 2, theta_hat, 2, u_prev, 1, u, 1, &info));
    CHECK(dmpc_plant_step(truth, u, 1, theta_true, 2, y, 1));
    CHECK(dmpc_estimator_push(estimator, x, 2, u, 1, y, 1));
    if (t >= 1) {
      DmpcSolveInfo estimate_info = {.struct_size = sizeof(DmpcSolveInfo)};
      CHECK(dmpc_estimate_theta(estimator, theta_hat, 2, &estimate_info));
    }
    if (t % 4 == 0 || t == 24)
      printf("  t = %2d: u = %+.4f, y = %.5f, theta_hat = (%.6f, %.6f), mpc iterations %zu\n", t,
             u[0], y[0], theta_hat[0], theta_hat[1], info.iterations);
    u_prev[0] = u[0];
  }
  double plan[8];
  CHECK(dmpc_mpc_plan(mpc, plan, 8));
  size_t history = 0;
  CHECK(dmpc_mpc_loss_history(mpc, NULL, 0, &history));

  int failures = 0;
  /* Noise-free records of an identifiable linear map: the estimate is exact to round-off. */
  for (int i = 0; i < 2; ++i)
    if (!(fabs(theta_hat[i] - theta_true[i]) < 1e-8)) {
      fprintf(stderr, "theta_hat[%d] = %.12f, true %.12f\n", i, theta_hat[i], theta_true[i]);
      ++failures;
    }
  /* The set point is reachable within the bounds; after 25 steps y has settled on it. */
  if (!(fabs(y[0] - 1.0) < 1e-2)) {
    fprintf(stderr, "y = %.6f did not settle at the set point 1\n", y[0]);
    ++failures;
  }
  printf("last solve: %zu loss values recorded, plan[0] = %+.4f\n", history, plan[0]);

  /* Free in an order other than creation: each object owns its own plant copy. */
  dmpc_plant_free(truth);
  dmpc_mpc_free(mpc);
  dmpc_estimator_free(estimator);
  return failures;
}

int main(void) {
  printf("diffmpc %s (header %d.%d.%d, ABI %u)\n", dmpc_version(), DMPC_VERSION_MAJOR,
         DMPC_VERSION_MINOR, DMPC_VERSION_PATCH, dmpc_abi_version());
  if (dmpc_abi_version() != DMPC_ABI_VERSION) {
    fprintf(stderr, "library ABI %u does not match the header's %d\n", dmpc_abi_version(),
            DMPC_ABI_VERSION);
    return EXIT_FAILURE;
  }
  DmpcPlant *plant = NULL;
  CHECK(dmpc_plant_create(PLANT, &plant));
  int failures = rollout_and_gradient(plant) + closed_loop(plant);
  dmpc_plant_free(plant);
  if (failures != 0) {
    fprintf(stderr, "linear_example: %d check(s) failed\n", failures);
    return EXIT_FAILURE;
  }
  printf("linear_example: all checks passed\n");
  return EXIT_SUCCESS;
}
