/* A caller built against the first released header (layout v1 of the options structs, without
 * the trailing time_limit_s) or the second (v2 of DmpcMpcOptions, without the trailing
 * warm_start_moments) keeps working with this library: its smaller struct_size is recognised and
 * the missing fields take their defaults. An unknown larger size is refused with a message. The
 * structs below are verbatim copies of those headers' definitions. */
#include <stdint.h>
#include <string.h>

#include "common.h"

typedef struct MpcOptionsV1 {
  size_t struct_size;
  size_t horizon;
  uint32_t solver;
  size_t max_iterations;
  double learning_rate;
  double beta1;
  double beta2;
  double epsilon;
  double tolerance;
  double armijo_c;
  double backtrack_factor;
  size_t max_backtracks;
  uint32_t warm_start;
  size_t checkpoint_states;
  double constraint_tolerance;
  size_t max_outer_iterations;
  double penalty;
} MpcOptionsV1;

typedef struct MpcOptionsV2 {
  MpcOptionsV1 v1;
  double time_limit_s;
} MpcOptionsV2;

typedef struct EstimatorOptionsV1 {
  size_t struct_size;
  size_t window;
  size_t capacity;
  uint32_t solver;
  size_t max_iterations;
  double learning_rate;
  double tolerance;
  double output_scale;
} EstimatorOptionsV1;

static const char *PLANT =
    "{\"kind\": \"linear\", \"A\": [[0.9]], \"B\": [[0.5]], \"C\": [[1.0]], \"D\": [[0.2]],"
    " \"x0\": [0.0], \"parameters\": [\"D.0.0\"]}";
static const char *OBJECTIVE =
    "{\"terms\": [{\"type\": \"track\", \"outputs\": [0], \"reference\": [1.0], \"weight\": 1.0}]}";

int main(void) {
  int failures = 0;
  DmpcPlant *p = NULL;
  CHECK(dmpc_plant_create(PLANT, &p));

  /* A v1 caller cannot call *_options_default (it writes this header's larger struct), so it
   * fills its struct field by field, as such a caller would have. */
  MpcOptionsV1 mo;
  memset(&mo, 0, sizeof mo);
  mo.struct_size = sizeof mo;
  mo.horizon = 4;
  mo.solver = 0;
  mo.max_iterations = 30;
  mo.learning_rate = 0.05;
  mo.beta1 = 0.9;
  mo.beta2 = 0.999;
  mo.epsilon = 1e-8;
  mo.tolerance = 1e-10;
  mo.armijo_c = 1e-4;
  mo.backtrack_factor = 0.5;
  mo.max_backtracks = 20;
  mo.warm_start = 1;
  mo.checkpoint_states = 0;
  mo.constraint_tolerance = 1e-6;
  mo.max_outer_iterations = 20;
  mo.penalty = 10.0;
  DmpcMpc *m = NULL;
  CHECK(dmpc_mpc_create(p, (const DmpcMpcOptions *)&mo, OBJECTIVE, &m));
  double x[1] = {0.0}, theta[1] = {0.2}, u_prev[1] = {0.0}, u[1] = {0.0};
  DmpcSolveInfo info;
  memset(&info, 0, sizeof info);
  info.struct_size = sizeof info;
  CHECK(dmpc_mpc_solve(m, x, 1, theta, 1, u_prev, 1, u, 1, &info));
  if (info.status == DMPC_SOLVE_TIME_LIMIT || info.iterations == 0) {
    fprintf(stderr, "FAIL a v1 controller must run without a time limit\n");
    ++failures;
  }
  dmpc_mpc_free(m);

  /* v2: the same fields and a time limit. */
  MpcOptionsV2 mo2;
  memset(&mo2, 0, sizeof mo2);
  mo2.v1 = mo;
  mo2.v1.struct_size = sizeof mo2;
  mo2.time_limit_s = 10.0;
  m = NULL;
  CHECK(dmpc_mpc_create(p, (const DmpcMpcOptions *)&mo2, OBJECTIVE, &m));
  CHECK(dmpc_mpc_solve(m, x, 1, theta, 1, u_prev, 1, u, 1, &info));
  if (info.iterations == 0) {
    fprintf(stderr, "FAIL a v2 controller must run\n");
    ++failures;
  }
  dmpc_mpc_free(m);

  EstimatorOptionsV1 eo;
  memset(&eo, 0, sizeof eo);
  eo.struct_size = sizeof eo;
  eo.window = 0;
  eo.capacity = 100;
  eo.solver = 1;
  eo.max_iterations = 20;
  eo.learning_rate = 1e-3;
  eo.tolerance = 1e-12;
  eo.output_scale = 1.0;
  DmpcEstimator *e = NULL;
  CHECK(dmpc_estimator_create(p, (const DmpcEstimatorOptions *)&eo, &e));
  double y[1] = {0.2 * 0.5};
  double u1[1] = {0.5};
  CHECK(dmpc_estimator_push(e, x, 1, u1, 1, y, 1));
  double estimate[1] = {0.0};
  CHECK(dmpc_estimate_theta(e, estimate, 1, NULL));
  if (estimate[0] < 0.19 || estimate[0] > 0.21) {
    fprintf(stderr, "FAIL the v1 estimator should recover D = 0.2, got %g\n", estimate[0]);
    ++failures;
  }
  dmpc_estimator_free(e);

  /* A size from a future header (larger than any known layout) is refused, with a message. */
  DmpcMpcOptions big[2];
  CHECK(dmpc_mpc_options_default(&big[0]));
  big[0].struct_size = sizeof big[0] + 16;
  DmpcStatus status = dmpc_mpc_create(p, &big[0], OBJECTIVE, &m);
  char *message = last_error();
  if (status != DMPC_ERROR_INVALID_ARGUMENT || strstr(message, "struct_size") == NULL || m != NULL) {
    fprintf(stderr, "FAIL an unknown larger options size: %s \"%s\"\n", dmpc_status_string(status),
            message);
    ++failures;
  } else {
    printf("ok   larger size refused: %s\n", message);
  }
  free(message);

  dmpc_plant_free(p);
  if (failures == 0) printf("options_v1: v1 and v2 callers work, an unknown size is refused\n");
  return failures == 0 ? EXIT_SUCCESS : EXIT_FAILURE;
}
