/* Two threads, each with its own plant, controller and estimator, running the same closed loop
 * as a sequential run: the results must be bit-identical (no shared mutable state in the
 * library). Then two threads share one const plant handle for rollouts (calls on a const
 * handle may overlap; the library serialises them). */
#include <pthread.h>
#include <string.h>

#include "common.h"

#define STEPS 15

static const char *PLANTS[2] = {
    "{\"kind\": \"linear\", \"A\": [[0.9, 0.1], [0.0, 0.8]], \"B\": [[0.0], [0.5]],"
    " \"C\": [[1.0, 0.0]], \"D\": [[0.3]], \"x0\": [0.0, 0.0], \"parameters\": [\"D.0.0\", \"C.0.1\"]}",
    "{\"kind\": \"linear\", \"A\": [[0.7, 0.2], [-0.1, 0.95]], \"B\": [[0.1], [0.3]],"
    " \"C\": [[1.0, 0.5]], \"D\": [[0.1]], \"x0\": [0.5, -0.2], \"parameters\": [\"D.0.0\", \"C.0.1\"]}"};

static const char *OBJECTIVE =
    "{\"terms\": [{\"type\": \"track\", \"outputs\": [0], \"reference\": [0.8], \"weight\": 1.0},"
    " {\"type\": \"smooth\", \"weight\": 1e-3}]}";

typedef struct {
  int which;
  double u[STEPS];
  double theta[2];
} Loop;

static void *closed_loop(void *arg) {
  Loop *loop = arg;
  DmpcPlant *model = NULL, *truth = NULL;
  CHECK(dmpc_plant_create(PLANTS[loop->which], &model));
  CHECK(dmpc_plant_clone(model, &truth));
  DmpcMpcOptions options;
  CHECK(dmpc_mpc_options_default(&options));
  options.horizon = 6;
  options.solver = DMPC_MPC_PROJECTED_ADAM;
  options.max_iterations = 60;
  DmpcMpc *mpc = NULL;
  CHECK(dmpc_mpc_create(model, &options, OBJECTIVE, &mpc));
  DmpcEstimator *estimator = NULL;
  CHECK(dmpc_estimator_create(model, NULL, &estimator));
  const double theta_true[2] = {0.45, 0.15};
  double theta[2], u_prev[1] = {0.0}, x[2], y[1];
  CHECK(dmpc_plant_nominal_theta(model, theta, 2));
  for (int t = 0; t < STEPS; ++t) {
    CHECK(dmpc_plant_get_state(truth, x, 2));
    CHECK(dmpc_mpc_solve(mpc, x, 2, theta, 2, u_prev, 1, &loop->u[t], 1, NULL));
    CHECK(dmpc_plant_step(truth, &loop->u[t], 1, theta_true, 2, y, 1));
    CHECK(dmpc_estimator_push(estimator, x, 2, &loop->u[t], 1, y, 1));
    CHECK(dmpc_estimate_theta(estimator, theta, 2, NULL));
    u_prev[0] = loop->u[t];
  }
  memcpy(loop->theta, theta, sizeof theta);
  dmpc_mpc_free(mpc);
  dmpc_estimator_free(estimator);
  dmpc_plant_free(truth);
  dmpc_plant_free(model);
  return NULL;
}

typedef struct {
  const DmpcPlant *plant;
  double seed;
  double y[40];
} Rollouts;

static void *rollouts(void *arg) {
  Rollouts *r = arg;
  double u[40];
  const double theta[2] = {0.3, 0.0};
  for (int k = 0; k < 40; ++k) u[k] = 0.5 * (k % 7) / 7.0 - r->seed;
  for (int repeat = 0; repeat < 200; ++repeat)
    CHECK(dmpc_rollout(r->plant, NULL, 0, u, 40, theta, 2, r->y, 40, NULL, 0));
  return NULL;
}

int main(void) {
  Loop sequential[2] = {{.which = 0}, {.which = 1}}, parallel[2] = {{.which = 0}, {.which = 1}};
  closed_loop(&sequential[0]);
  closed_loop(&sequential[1]);
  pthread_t threads[2];
  for (int i = 0; i < 2; ++i)
    if (pthread_create(&threads[i], NULL, closed_loop, &parallel[i]) != 0) return EXIT_FAILURE;
  for (int i = 0; i < 2; ++i) pthread_join(threads[i], NULL);
  int failures = 0;
  for (int i = 0; i < 2; ++i) {
    if (memcmp(sequential[i].u, parallel[i].u, sizeof sequential[i].u) != 0 ||
        memcmp(sequential[i].theta, parallel[i].theta, sizeof sequential[i].theta) != 0) {
      fprintf(stderr, "loop %d: the threaded run differs from the sequential one\n", i);
      ++failures;
    }
    printf("loop %d: u[last] = %+.6f, theta = (%.6f, %.6f), identical to sequential: %s\n", i,
           parallel[i].u[STEPS - 1], parallel[i].theta[0], parallel[i].theta[1],
           failures ? "no" : "yes");
  }

  DmpcPlant *shared = NULL;
  CHECK(dmpc_plant_create(PLANTS[1], &shared));
  Rollouts alone[2] = {{shared, 0.1, {0}}, {shared, 0.3, {0}}};
  Rollouts together[2] = {{shared, 0.1, {0}}, {shared, 0.3, {0}}};
  rollouts(&alone[0]);
  rollouts(&alone[1]);
  for (int i = 0; i < 2; ++i)
    if (pthread_create(&threads[i], NULL, rollouts, &together[i]) != 0) return EXIT_FAILURE;
  for (int i = 0; i < 2; ++i) pthread_join(threads[i], NULL);
  for (int i = 0; i < 2; ++i)
    if (memcmp(alone[i].y, together[i].y, sizeof alone[i].y) != 0) {
      fprintf(stderr, "shared plant: thread %d's rollouts differ\n", i);
      ++failures;
    }
  dmpc_plant_free(shared);
  if (failures) return EXIT_FAILURE;
  printf("threads: all results identical to the sequential runs\n");
  return EXIT_SUCCESS;
}
