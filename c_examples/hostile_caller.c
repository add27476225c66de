/* Every way a C caller can misuse the API: NULL for every pointer argument, wrong lengths,
 * NaN/Inf, wrong struct_size, malformed and unknown-key JSON, out-of-range output indices, use
 * after a failed create, calls in the wrong order, and freeing in every order. Each must return
 * the documented status with a message naming the problem, and nothing may crash or leak (CI
 * runs this under valgrind). */
#include <math.h>
#include <string.h>

#include "common.h"

static int failures = 0;
static int checks = 0;

static void expect(const char *call, DmpcStatus got, DmpcStatus want, const char *needle) {
  char *message = last_error();
  int ok = got == want && (needle == NULL || strstr(message, needle) != NULL);
  ++checks;
  if (!ok) {
    ++failures;
    fprintf(stderr, "FAIL %s\n  returned %s: \"%s\"\n  expected %s with \"%s\"\n", call,
            dmpc_status_string(got), message, dmpc_status_string(want), needle ? needle : "");
  } else if (got != DMPC_OK) {
    printf("ok   %-28s %s\n", dmpc_status_string(got), message);
  }
  free(message);
}

#define EXPECT(call, want, needle) expect(#call, (call), (want), (needle))
#define NULLP DMPC_ERROR_NULL_POINTER
#define LEN DMPC_ERROR_LENGTH_MISMATCH
#define INVALID DMPC_ERROR_INVALID_ARGUMENT

static const char *PLANT =
    "{\"kind\": \"linear\", \"A\": [[0.9, 0.1], [0.0, 0.8]], \"B\": [[0.0], [0.5]],"
    " \"C\": [[1.0, 0.0]], \"D\": [[0.3]], \"x0\": [0.1, 0.0],"
    " \"parameters\": [\"D.0.0\", \"C.0.1\"]}";
static const char *OBJECTIVE =
    "{\"terms\": [{\"type\": \"track\", \"outputs\": [0], \"reference\": [1.0], \"weight\": 1.0}]}";

static DmpcPlant *make_plant(void) {
  DmpcPlant *p = NULL;
  CHECK(dmpc_plant_create(PLANT, &p));
  return p;
}

static void null_pointers(void) {
  DmpcPlant *p = make_plant(), *out = NULL;
  DmpcDims dims;
  double x[2] = {0.1, 0.2}, u[3] = {0.1, 0.2, 0.3}, th[2] = {0.3, 0.0}, y[3], one[1] = {0.0};
  size_t n = 0;
  EXPECT(dmpc_plant_create(NULL, &out), NULLP, "config_json is NULL");
  EXPECT(dmpc_plant_create(PLANT, NULL), NULLP, "out is NULL");
  EXPECT(dmpc_plant_create_default(NULL, &out), NULLP, "name is NULL");
  EXPECT(dmpc_plant_create_default("ipf", NULL), NULLP, "out is NULL");
  EXPECT(dmpc_plant_clone(NULL, &out), NULLP, "plant handle");
  EXPECT(dmpc_plant_clone(p, NULL), NULLP, "out is NULL");
  EXPECT(dmpc_plant_dims(NULL, &dims), NULLP, "plant handle");
  EXPECT(dmpc_plant_dims(p, NULL), NULLP, "out is NULL");
  EXPECT(dmpc_plant_nominal_input(NULL, one, 1), NULLP, "plant handle");
  EXPECT(dmpc_plant_nominal_input(p, NULL, 1), NULLP, "u is NULL but its length is 1");
  EXPECT(dmpc_plant_nominal_theta(NULL, th, 2), NULLP, "plant handle");
  EXPECT(dmpc_plant_nominal_theta(p, NULL, 2), NULLP, "theta is NULL");
  EXPECT(dmpc_plant_get_state(NULL, x, 2), NULLP, "plant handle");
  EXPECT(dmpc_plant_get_state(p, NULL, 2), NULLP, "x is NULL");
  EXPECT(dmpc_plant_set_state(NULL, x, 2), NULLP, "plant handle");
  EXPECT(dmpc_plant_set_state(p, NULL, 2), NULLP, "x is NULL");
  EXPECT(dmpc_plant_reset_state(NULL), NULLP, "plant handle");
  EXPECT(dmpc_plant_step(NULL, u, 1, th, 2, y, 1), NULLP, "plant handle");
  EXPECT(dmpc_plant_step(p, NULL, 1, th, 2, y, 1), NULLP, "u is NULL");
  EXPECT(dmpc_plant_step(p, u, 1, NULL, 2, y, 1), NULLP, "theta is NULL");
  EXPECT(dmpc_plant_step(p, u, 1, th, 2, NULL, 1), NULLP, "y is NULL");
  EXPECT(dmpc_plant_set_progress(NULL, NULL, NULL), NULLP, "plant handle");
  EXPECT(dmpc_plant_state_layout(NULL, NULL, 0, &n), NULLP, "plant handle");
  EXPECT(dmpc_plant_state_layout(p, NULL, 4, &n), NULLP, "buf is NULL");
  EXPECT(dmpc_plant_state_layout(p, NULL, 0, NULL), NULLP, "length is NULL");
  EXPECT(dmpc_rollout(NULL, NULL, 0, u, 3, th, 2, y, 3, NULL, 0), NULLP, "plant handle");
  EXPECT(dmpc_rollout(p, NULL, 2, u, 3, th, 2, y, 3, NULL, 0), NULLP, "x0 is NULL but its length is 2");
  EXPECT(dmpc_rollout(p, NULL, 0, NULL, 3, th, 2, y, 3, NULL, 0), NULLP, "u_seq is NULL");
  EXPECT(dmpc_rollout(p, NULL, 0, u, 3, NULL, 2, y, 3, NULL, 0), NULLP, "theta is NULL");
  EXPECT(dmpc_rollout(p, NULL, 0, u, 3, th, 2, NULL, 3, NULL, 0), NULLP, "y_seq is NULL");
  EXPECT(dmpc_rollout(p, NULL, 0, u, 3, th, 2, y, 3, NULL, 2), NULLP, "x_final is NULL");
  EXPECT(dmpc_gradient(NULL, NULL, 0, u, 3, th, 2, y, 3, NULL, 0, NULL, 0, NULL, 0, NULL, 0), NULLP, "plant handle");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 3, th, 2, NULL, 3, NULL, 0, NULL, 0, NULL, 0, NULL, 0), NULLP, "y_bar is NULL");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 3, th, 2, y, 3, NULL, 2, NULL, 0, NULL, 0, NULL, 0), NULLP, "x_final_bar is NULL");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 3, th, 2, y, 3, NULL, 0, NULL, 3, NULL, 0, NULL, 0), NULLP, "u_bar is NULL");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 3, th, 2, y, 3, NULL, 0, NULL, 0, NULL, 2, NULL, 0), NULLP, "theta_bar is NULL");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 3, th, 2, y, 3, NULL, 0, NULL, 0, NULL, 0, NULL, 2), NULLP, "x0_bar is NULL");
  /* Every output declined with (NULL, 0) is allowed. */
  EXPECT(dmpc_rollout(p, NULL, 0, u, 3, th, 2, y, 3, NULL, 0), DMPC_OK, NULL);
  EXPECT(dmpc_gradient(p, NULL, 0, u, 3, th, 2, y, 3, NULL, 0, NULL, 0, NULL, 0, NULL, 0), DMPC_OK, NULL);

  DmpcMpcOptions mo;
  DmpcEstimatorOptions eo;
  DmpcMpc *m = NULL;
  DmpcEstimator *e = NULL;
  EXPECT(dmpc_mpc_options_default(NULL), NULLP, "options is NULL");
  EXPECT(dmpc_estimator_options_default(NULL), NULLP, "options is NULL");
  CHECK(dmpc_mpc_options_default(&mo));
  CHECK(dmpc_estimator_options_default(&eo));
  EXPECT(dmpc_mpc_create(NULL, &mo, OBJECTIVE, &m), NULLP, "plant handle");
  EXPECT(dmpc_mpc_create(p, &mo, NULL, &m), NULLP, "objective_json is NULL");
  EXPECT(dmpc_mpc_create(p, &mo, OBJECTIVE, NULL), NULLP, "out is NULL");
  EXPECT(dmpc_mpc_create_with_terms(p, &mo, OBJECTIVE, NULL, 1, &m), NULLP, "terms is NULL");
  DmpcCustomTerm no_callback = {NULL, NULL, 1.0};
  EXPECT(dmpc_mpc_create_with_terms(p, &mo, OBJECTIVE, &no_callback, 1, &m), NULLP, "terms[0].evaluate");
  EXPECT(dmpc_estimator_create(NULL, &eo, &e), NULLP, "plant handle");
  EXPECT(dmpc_estimator_create(p, &eo, NULL), NULLP, "out is NULL");
  /* NULL options mean the defaults. */
  EXPECT(dmpc_mpc_create(p, NULL, OBJECTIVE, &m), DMPC_OK, NULL);
  EXPECT(dmpc_estimator_create(p, NULL, &e), DMPC_OK, NULL);

  double lo[1] = {-1.0}, hi[1] = {1.0}, rate[1] = {0.5}, buf[4];
  EXPECT(dmpc_mpc_set_bounds(NULL, lo, hi, 1, rate, 1), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_set_bounds(m, NULL, hi, 1, rate, 1), NULLP, "u_min is NULL");
  EXPECT(dmpc_mpc_set_bounds(m, lo, NULL, 1, rate, 1), NULLP, "u_max is NULL");
  EXPECT(dmpc_mpc_set_bounds(m, lo, hi, 1, NULL, 1), NULLP, "du_max is NULL");
  /* (NULL, 0) for du_max: no rate limit. */
  EXPECT(dmpc_mpc_set_bounds(m, lo, hi, 1, NULL, 0), DMPC_OK, NULL);
  EXPECT(dmpc_mpc_set_learning_rates(NULL, rate, 1), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_set_learning_rates(m, NULL, 1), NULLP, "rates is NULL");
  EXPECT(dmpc_mpc_set_plan(NULL, buf, 4), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_set_plan(m, NULL, 4), NULLP, "u_seq is NULL");
  EXPECT(dmpc_mpc_reset(NULL), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_solve(NULL, x, 2, th, 2, one, 1, one, 1, NULL), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_solve(m, NULL, 2, th, 2, one, 1, one, 1, NULL), NULLP, "x_hat is NULL");
  EXPECT(dmpc_mpc_solve(m, x, 2, NULL, 2, one, 1, one, 1, NULL), NULLP, "theta_hat is NULL");
  EXPECT(dmpc_mpc_solve(m, x, 2, th, 2, NULL, 1, one, 1, NULL), NULLP, "u_prev is NULL");
  EXPECT(dmpc_mpc_solve(m, x, 2, th, 2, one, 1, NULL, 1, NULL), NULLP, "u_apply is NULL");
  EXPECT(dmpc_mpc_plan(NULL, buf, 4), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_plan(m, NULL, 4), NULLP, "u_seq is NULL");
  EXPECT(dmpc_mpc_predicted_outputs(NULL, buf, 4), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_predicted_outputs(m, NULL, 4), NULLP, "y_seq is NULL");
  EXPECT(dmpc_mpc_loss_history(NULL, buf, 4, &n), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_loss_history(m, NULL, 4, &n), NULLP, "buf is NULL");
  EXPECT(dmpc_mpc_loss_history(m, buf, 4, NULL), NULLP, "written is NULL");

  uint32_t kinds[2] = {DMPC_REPARAM_LOG, DMPC_REPARAM_IDENTITY};
  EXPECT(dmpc_estimator_set_bounds(NULL, lo, hi, 1), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_set_bounds(e, NULL, th, 2), NULLP, "theta_min is NULL");
  EXPECT(dmpc_estimator_set_bounds(e, th, NULL, 2), NULLP, "theta_max is NULL");
  EXPECT(dmpc_estimator_set_prior(NULL, th, 2, 1.0), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_set_prior(e, NULL, 2, 1.0), NULLP, "theta_bar is NULL");
  EXPECT(dmpc_estimator_set_output_weights(NULL, one, 1), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_set_output_weights(e, NULL, 1), NULLP, "weights is NULL");
  EXPECT(dmpc_estimator_set_reparameterization(NULL, kinds, 2, NULL, 0), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_set_reparameterization(e, NULL, 2, NULL, 0), NULLP, "kinds is NULL");
  EXPECT(dmpc_estimator_set_reparameterization(e, kinds, 2, NULL, 2), NULLP, "scales is NULL");
  EXPECT(dmpc_estimator_push(NULL, x, 2, one, 1, one, 1), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_push(e, NULL, 2, one, 1, one, 1), NULLP, "x_start is NULL");
  EXPECT(dmpc_estimator_push(e, x, 2, NULL, 1, one, 1), NULLP, "u is NULL");
  EXPECT(dmpc_estimator_push(e, x, 2, one, 1, NULL, 1), NULLP, "y is NULL");
  EXPECT(dmpc_estimator_record_count(NULL, &n), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_record_count(e, NULL), NULLP, "count is NULL");
  EXPECT(dmpc_estimator_clear(NULL), NULLP, "estimator handle");
  EXPECT(dmpc_estimate_theta(NULL, th, 2, NULL), NULLP, "estimator handle");
  EXPECT(dmpc_estimate_theta(e, NULL, 2, NULL), NULLP, "theta is NULL");
  EXPECT(dmpc_estimator_standard_errors(NULL, th, 2, buf, 2), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_standard_errors(e, NULL, 2, buf, 2), NULLP, "theta is NULL");
  EXPECT(dmpc_estimator_standard_errors(e, th, 2, NULL, 2), NULLP, "se is NULL");
  EXPECT(dmpc_estimator_loss_history(NULL, buf, 4, &n), NULLP, "estimator handle");
  EXPECT(dmpc_estimator_loss_history(e, NULL, 4, &n), NULLP, "buf is NULL");
  EXPECT(dmpc_estimator_loss_history(e, buf, 4, NULL), NULLP, "written is NULL");

  /* The error functions accept NULL too. */
  if (dmpc_last_error_message(NULL, 0) == 0) {
    fprintf(stderr, "FAIL dmpc_last_error_message(NULL, 0) should report the last message's length\n");
    ++failures;
  }
  if (strcmp(dmpc_status_string((DmpcStatus)99), "DMPC_UNKNOWN_STATUS") != 0) {
    fprintf(stderr, "FAIL dmpc_status_string(99)\n");
    ++failures;
  }
  dmpc_plant_free(NULL);
  dmpc_mpc_free(NULL);
  dmpc_estimator_free(NULL);
  dmpc_estimator_free(e);
  dmpc_mpc_free(m);
  dmpc_plant_free(p);
}

static void lengths_and_numbers(void) {
  DmpcPlant *p = make_plant();
  double x[3] = {0.1, 0.2, 0.3}, u[4] = {0.1, 0.2, 0.3, 0.4}, th[3] = {0.3, 0.0, 0.0}, y[4];
  double nan_u[2] = {0.1, NAN}, inf_th[2] = {INFINITY, 0.0};
  EXPECT(dmpc_rollout(p, x, 3, u, 2, th, 2, y, 2, NULL, 0), LEN, "x0 has 3 values, expected 2");
  EXPECT(dmpc_rollout(p, NULL, 0, u, 2, th, 3, y, 2, NULL, 0), LEN, "theta has 3 values, expected 2");
  EXPECT(dmpc_rollout(p, NULL, 0, u, 2, th, 2, y, 3, NULL, 0), LEN, "y_seq has length 3, expected 2");
  EXPECT(dmpc_rollout(p, NULL, 0, u, 2, th, 2, y, 2, x, 3), LEN, "x_final has length 3, expected 2");
  EXPECT(dmpc_rollout(p, NULL, 0, NULL, 0, th, 2, y, 0, NULL, 0), LEN, "u has 0 values");
  EXPECT(dmpc_rollout(p, NULL, 0, nan_u, 2, th, 2, y, 2, NULL, 0), DMPC_ERROR_NON_FINITE, "u[1] is NaN");
  EXPECT(dmpc_rollout(p, NULL, 0, u, 2, inf_th, 2, y, 2, NULL, 0), DMPC_ERROR_NON_FINITE, "theta[0] is inf");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 2, th, 2, y, 3, NULL, 0, NULL, 0, NULL, 0, NULL, 0), LEN, "y_bar has 3 values, expected 2");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 2, th, 2, y, 2, NULL, 0, y, 3, NULL, 0, NULL, 0), LEN, "u_bar has length 3, expected 2");
  EXPECT(dmpc_gradient(p, NULL, 0, u, 2, th, 2, y, 2, NULL, 0, NULL, 0, y, 1, NULL, 0), LEN, "theta_bar has length 1");
  EXPECT(dmpc_plant_step(p, u, 2, th, 2, y, 1), LEN, "u has 2 values, expected 1");
  EXPECT(dmpc_plant_step(p, u, 1, th, 2, y, 2), LEN, "y has length 2, expected 1");
  EXPECT(dmpc_plant_step(p, nan_u + 1, 1, th, 2, y, 1), DMPC_ERROR_NON_FINITE, "u[0] is NaN");
  EXPECT(dmpc_plant_set_state(p, x, 3), LEN, "x has 3 values, expected 2");
  EXPECT(dmpc_plant_set_state(p, inf_th, 2), DMPC_ERROR_NON_FINITE, "x[0] is inf");
  EXPECT(dmpc_plant_get_state(p, x, 1), LEN, "x has length 1, expected 2");

  DmpcMpc *m = NULL;
  CHECK(dmpc_mpc_create(p, NULL, OBJECTIVE, &m));
  double lo[2] = {1.0, 0.0}, hi[2] = {-1.0, 0.0}, rate[1] = {0.5}, one[1] = {0.0};
  EXPECT(dmpc_mpc_set_bounds(m, lo, hi, 2, rate, 1), LEN, "u_min has 2 values, expected nu = 1");
  EXPECT(dmpc_mpc_set_bounds(m, lo, hi, 1, rate, 1), INVALID, "u_min");
  EXPECT(dmpc_mpc_set_learning_rates(m, lo, 2), LEN, "learning rates has 2 values, expected 1");
  EXPECT(dmpc_mpc_set_learning_rates(m, hi, 1), INVALID, "learning rate of input 0 must be > 0");
  EXPECT(dmpc_mpc_solve(m, x, 2, th, 2, one, 1, one, 2, NULL), LEN, "u_apply has length 2, expected 1");
  EXPECT(dmpc_mpc_solve(m, x, 2, th, 2, nan_u + 1, 1, one, 1, NULL), DMPC_ERROR_NON_FINITE, "u_prev[0] is NaN");
  EXPECT(dmpc_mpc_solve(m, x, 1, th, 2, one, 1, one, 1, NULL), LEN, "x_hat has 1 values, expected 2");
  EXPECT(dmpc_mpc_set_plan(m, u, 3), LEN, "plan has 3 values");

  DmpcEstimator *e = NULL;
  CHECK(dmpc_estimator_create(p, NULL, &e));
  EXPECT(dmpc_estimator_push(e, x, 2, u, 2, y, 1), LEN, "u has 2 values, expected 1");
  EXPECT(dmpc_estimator_push(e, x, 2, u, 1, nan_u, 2), LEN, "y has 2 values, expected 1");
  EXPECT(dmpc_estimator_push(e, x, 2, u, 1, nan_u + 1, 1), DMPC_ERROR_NON_FINITE, "y[0] is NaN");
  EXPECT(dmpc_estimator_set_bounds(e, lo, hi, 2), INVALID, "inverted bounds");
  EXPECT(dmpc_estimator_set_bounds(e, th, th, 3), LEN, "theta_min has 3 values, expected ntheta = 2");
  EXPECT(dmpc_estimator_set_prior(e, th, 2, -1.0), INVALID, "lambda must be finite and ≥ 0");
  EXPECT(dmpc_estimator_set_prior(e, th, 2, NAN), INVALID, "lambda");
  EXPECT(dmpc_estimator_set_output_weights(e, hi, 1), INVALID, "output weight 0 must be ≥ 0");
  uint32_t bad_kind[2] = {7, 0}, scale_kind[2] = {DMPC_REPARAM_SCALE, DMPC_REPARAM_IDENTITY};
  double scales[2] = {-2.0, 1.0};
  EXPECT(dmpc_estimator_set_reparameterization(e, bad_kind, 2, NULL, 0), INVALID, "kinds[0] = 7");
  EXPECT(dmpc_estimator_set_reparameterization(e, scale_kind, 2, NULL, 0), LEN, "scales has 0 values");
  EXPECT(dmpc_estimator_set_reparameterization(e, scale_kind, 2, scales, 2), INVALID, "scale must be finite and > 0");
  EXPECT(dmpc_estimator_set_reparameterization(e, scale_kind, 1, scales, 1), LEN, "expected ntheta = 2");
  dmpc_mpc_free(m);
  dmpc_estimator_free(e);
  dmpc_plant_free(p);
}

static void options_and_configs(void) {
  DmpcPlant *p = make_plant(), *bad = NULL;
  DmpcMpc *m = NULL;
  DmpcEstimator *e = NULL;
  DmpcMpcOptions mo;
  DmpcEstimatorOptions eo;
  CHECK(dmpc_mpc_options_default(&mo));
  CHECK(dmpc_estimator_options_default(&eo));
  if (mo.struct_size != sizeof mo || eo.struct_size != sizeof eo) {
    fprintf(stderr, "FAIL *_options_default did not set struct_size\n");
    ++failures;
  }
  /* Neither a released layout (v1 = sizeof - 8) nor this header's: refused. */
  mo.struct_size = sizeof mo - 4;
  EXPECT(dmpc_mpc_create(p, &mo, OBJECTIVE, &m), INVALID, "no released layout");
  mo.struct_size = sizeof mo + 8;
  EXPECT(dmpc_mpc_create(p, &mo, OBJECTIVE, &m), INVALID, "options.struct_size is");
  mo.struct_size = sizeof mo;
  mo.solver = 42;
  EXPECT(dmpc_mpc_create(p, &mo, OBJECTIVE, &m), INVALID, "options.solver = 42");
  CHECK(dmpc_mpc_options_default(&mo));
  mo.horizon = 0;
  EXPECT(dmpc_mpc_create(p, &mo, OBJECTIVE, &m), INVALID, "horizon must be ≥ 1");
  CHECK(dmpc_mpc_options_default(&mo));
  mo.learning_rate = NAN;
  EXPECT(dmpc_mpc_create(p, &mo, OBJECTIVE, &m), INVALID, "learning_rate");
  CHECK(dmpc_mpc_options_default(&mo));
  mo.checkpoint_states = 2;
  EXPECT(dmpc_mpc_create(p, &mo, OBJECTIVE, &m), INVALID, "below 3");
  eo.struct_size = 0;
  EXPECT(dmpc_estimator_create(p, &eo, &e), INVALID, "options.struct_size is 0");
  CHECK(dmpc_estimator_options_default(&eo));
  eo.solver = 5;
  EXPECT(dmpc_estimator_create(p, &eo, &e), INVALID, "options.solver = 5");
  CHECK(dmpc_estimator_options_default(&eo));
  eo.window = eo.capacity + 1;
  EXPECT(dmpc_estimator_create(p, &eo, &e), INVALID, "exceeds capacity");
  if (m != NULL || e != NULL) {
    fprintf(stderr, "FAIL a failed create left a non-NULL handle\n");
    ++failures;
  }

  EXPECT(dmpc_plant_create("{\"kind\": \"linear\", \"A\": [[1.0]", &bad), DMPC_ERROR_CONFIG, "malformed JSON");
  EXPECT(dmpc_plant_create("[1, 2]", &bad), DMPC_ERROR_CONFIG, "kind");
  EXPECT(dmpc_plant_create("{\"kind\": \"reactor\"}", &bad), DMPC_ERROR_CONFIG, "unknown plant kind \"reactor\"");
  EXPECT(dmpc_plant_create("{\"kind\": \"linear\", \"A\": [[1.0]], \"B\": [[1.0]], \"C\": [[1.0]], \"Q\": 1}", &bad),
         DMPC_ERROR_CONFIG, "Q");
  EXPECT(dmpc_plant_create("{\"kind\": \"linear\", \"A\": [[1.0]], \"B\": [[1.0]], \"C\": [[1.0]], \"parameters\": [\"A.3.0\"]}", &bad),
         DMPC_ERROR_CONFIG, "A.3.0");
  EXPECT(dmpc_plant_create("\xff\xfe", &bad), INVALID, "not valid UTF-8");
  EXPECT(dmpc_plant_create_default("tokamak", &bad), INVALID, "unknown default plant \"tokamak\"");
  EXPECT(dmpc_mpc_create(p, NULL, "{\"terms\": [", &m), DMPC_ERROR_CONFIG, "malformed JSON");
  EXPECT(dmpc_mpc_create(p, NULL, "{\"terms\": [{\"type\": \"track\", \"outputs\": [0], \"reference\": [1.0], \"wieght\": 1}]}", &m),
         DMPC_ERROR_CONFIG, "wieght");
  EXPECT(dmpc_mpc_create(p, NULL, "{\"terms\": [{\"type\": \"smooth\"}], \"horizon\": 3}", &m), DMPC_ERROR_CONFIG, "horizon");
  EXPECT(dmpc_mpc_create(p, NULL, "{\"terms\": [{\"type\": \"track\", \"outputs\": [3], \"reference\": [1.0]}]}", &m),
         DMPC_ERROR_CONFIG, "3");
  EXPECT(dmpc_mpc_create(p, NULL, "{\"terms\": [{\"type\": \"ratio\", \"num\": 0, \"den\": 9}]}", &m),
         DMPC_ERROR_CONFIG, "9");
  EXPECT(dmpc_mpc_create(p, NULL, "{\"terms\": [{\"type\": \"levitate\"}]}", &m), DMPC_ERROR_CONFIG, "levitate");

  /* Use after a failed create: the out-pointer was reset to NULL, so the handle is rejected. */
  if (bad != NULL) {
    fprintf(stderr, "FAIL a failed dmpc_plant_create left *out non-NULL\n");
    ++failures;
  }
  DmpcDims dims;
  EXPECT(dmpc_plant_dims(bad, &dims), NULLP, "a failed create leaves it NULL");
  double u[1] = {0.0}, y[1];
  EXPECT(dmpc_mpc_solve(m, NULL, 0, NULL, 0, u, 1, y, 1, NULL), NULLP, "mpc handle");
  EXPECT(dmpc_mpc_create(bad, NULL, OBJECTIVE, &m), NULLP, "plant handle");
  dmpc_plant_free(bad);
  dmpc_plant_free(p);
}

static void call_order_and_info(void) {
  DmpcPlant *p = make_plant();
  DmpcMpc *m = NULL;
  DmpcEstimator *e = NULL;
  CHECK(dmpc_mpc_create(p, NULL, OBJECTIVE, &m));
  CHECK(dmpc_estimator_create(p, NULL, &e));
  double plan[5], th[2] = {0.3, 0.0}, x[2] = {0.0, 0.0}, u[1] = {0.0}, y[1] = {0.0};
  size_t n = 99;
  EXPECT(dmpc_mpc_plan(m, plan, 5), INVALID, "call dmpc_mpc_solve first");
  EXPECT(dmpc_mpc_predicted_outputs(m, plan, 5), INVALID, "there are no predicted outputs");
  EXPECT(dmpc_mpc_loss_history(m, NULL, 0, &n), DMPC_OK, NULL);
  if (n != 0) {
    fprintf(stderr, "FAIL the loss history before any solve should be empty, has %zu\n", n);
    ++failures;
  }
  EXPECT(dmpc_estimate_theta(e, th, 2, NULL), INVALID, "push records first");
  DmpcSolveInfo info = {.struct_size = 4};
  EXPECT(dmpc_mpc_solve(m, x, 2, th, 2, u, 1, u, 1, &info), INVALID, "info.struct_size is 4");
  CHECK(dmpc_estimator_push(e, x, 2, u, 1, y, 1));
  EXPECT(dmpc_estimate_theta(e, th, 2, &info), INVALID, "info.struct_size is 4");
  /* The plan has horizon x nu = 5 values; a wrong buffer length is named. */
  info.struct_size = sizeof info;
  EXPECT(dmpc_mpc_solve(m, x, 2, th, 2, u, 1, u, 1, &info), DMPC_OK, NULL);
  EXPECT(dmpc_mpc_plan(m, plan, 4), LEN, "u_seq has length 4, expected 5");
  EXPECT(dmpc_mpc_plan(m, plan, 5), DMPC_OK, NULL);
  /* horizon x ny = 5 predicted outputs, from the solve's own rollout of that plan. */
  EXPECT(dmpc_mpc_predicted_outputs(m, y, 1), LEN, "y_seq has length 1, expected 5");
  double predicted[5];
  EXPECT(dmpc_mpc_predicted_outputs(m, predicted, 5), DMPC_OK, NULL);
  double few[2];
  EXPECT(dmpc_mpc_loss_history(m, few, 2, &n), DMPC_OK, NULL);
  if (n != info.iterations && n < 2) {
    fprintf(stderr, "FAIL loss history length %zu\n", n);
    ++failures;
  }
  /* A truncated message is NUL-terminated and the full length is returned. */
  EXPECT(dmpc_mpc_plan(m, plan, 4), LEN, NULL);
  char small[6];
  size_t full = dmpc_last_error_message(small, sizeof small);
  if (strlen(small) != 5 || full <= 5 || strncmp(small, "dmpc_", 5) != 0) {
    fprintf(stderr, "FAIL truncated last error \"%s\" (full length %zu)\n", small, full);
    ++failures;
  }
  dmpc_estimator_free(e);
  dmpc_mpc_free(m);
  dmpc_plant_free(p);
}

/* Frees (plant, controller, estimator) in the order given by `order`, using the survivors
 * after each free. */
static void free_in_order(const int order[3]) {
  DmpcPlant *p = make_plant();
  DmpcMpc *m = NULL;
  DmpcEstimator *e = NULL;
  CHECK(dmpc_mpc_create(p, NULL, OBJECTIVE, &m));
  CHECK(dmpc_estimator_create(p, NULL, &e));
  double x[2] = {0.1, 0.0}, th[2] = {0.3, 0.0}, u[1] = {0.0}, y[1] = {0.2};
  for (int i = 0; i < 3; ++i) {
    switch (order[i]) {
      case 0: dmpc_plant_free(p); p = NULL; break;
      case 1: dmpc_mpc_free(m); m = NULL; break;
      default: dmpc_estimator_free(e); e = NULL; break;
    }
    if (p) CHECK(dmpc_rollout(p, NULL, 0, u, 1, th, 2, y, 1, NULL, 0));
    if (m) CHECK(dmpc_mpc_solve(m, x, 2, th, 2, u, 1, u, 1, NULL));
    if (e) {
      CHECK(dmpc_estimator_push(e, x, 2, u, 1, y, 1));
      CHECK(dmpc_estimate_theta(e, th, 2, NULL));
    }
  }
  ++checks;
}

int main(void) {
  null_pointers();
  lengths_and_numbers();
  options_and_configs();
  call_order_and_info();
  const int orders[6][3] = {{0, 1, 2}, {0, 2, 1}, {1, 0, 2}, {1, 2, 0}, {2, 0, 1}, {2, 1, 0}};
  for (int i = 0; i < 6; ++i) free_in_order(orders[i]);
  if (failures != 0) {
    fprintf(stderr, "hostile_caller: %d of %d checks failed\n", failures, checks);
    return EXIT_FAILURE;
  }
  printf("hostile_caller: all %d checks passed\n", checks);
  return EXIT_SUCCESS;
}
