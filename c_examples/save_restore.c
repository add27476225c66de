/* A controller restart (issue 17): a closed loop of MPC, parameter estimator and MHE on a linear
 * plant runs K steps, writes its three snapshots to a file, frees everything (the process would
 * exit here), creates fresh objects from the same config and options, reads the file back,
 * restores, and runs K more steps. The inputs, estimates and plans must equal, bit for bit, those
 * of a loop that never stopped. A truncated or corrupted snapshot is refused with a message and
 * changes nothing. Exit code 0 on success. */
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "common.h"

#define K 5
#define HORIZON 4

static const char *PLANT =
    "{\"kind\": \"linear\", \"A\": [[0.9, 0.2], [-0.1, 0.8]], \"B\": [[0.0], [0.5]],"
    " \"C\": [[1.0, 0.0], [0.3, 1.0]], \"D\": [[0.1], [0.0]], \"x0\": [0.3, -0.2],"
    " \"parameters\": [\"D.0.0\", \"C.1.0\"]}";
static const char *OBJECTIVE =
    "{\"terms\": [{\"type\": \"track\", \"outputs\": [0], \"reference\": [0.4]},"
    " {\"type\": \"smooth\", \"weight\": 0.01}]}";

typedef struct Loop {
  DmpcPlant *plant;
  DmpcMpc *mpc;
  DmpcEstimator *estimator;
  DmpcMhe *mhe;
} Loop;

/* What the caller itself carries from step to step. */
typedef struct Carry {
  double x_hat[2], theta[2], u_prev[1];
} Carry;

/* One step's numbers: u, theta, x_hat and the plan. */
typedef struct Trace {
  double values[1 + 2 + 2 + HORIZON];
} Trace;

static Loop create(void) {
  Loop l = {0};
  DmpcMpcOptions mo;
  CHECK(dmpc_mpc_options_default(&mo));
  mo.horizon = HORIZON;
  mo.solver = DMPC_MPC_PROJECTED_QUASI_NEWTON;
  DmpcEstimatorOptions eo;
  CHECK(dmpc_estimator_options_default(&eo));
  eo.solver = DMPC_ESTIMATOR_LEVENBERG_MARQUARDT;
  eo.window = 4;
  DmpcMheOptions ho;
  CHECK(dmpc_mhe_options_default(&ho));
  ho.window = 3;
  CHECK(dmpc_plant_create(PLANT, &l.plant));
  CHECK(dmpc_mpc_create(l.plant, &mo, OBJECTIVE, &l.mpc));
  CHECK(dmpc_estimator_create(l.plant, &eo, &l.estimator));
  CHECK(dmpc_mhe_create(l.plant, &ho, &l.mhe));
  return l;
}

/* Run-time settings made once, before the loop: a restore brings them back by itself. */
static void configure(Loop *l) {
  const double u_min[1] = {-1.0}, u_max[1] = {1.0}, du_max[1] = {0.4};
  CHECK(dmpc_mpc_set_bounds(l->mpc, u_min, u_max, 1, du_max, 1));
  const double theta_bar[2] = {0.1, 0.3};
  CHECK(dmpc_estimator_set_prior(l->estimator, theta_bar, 2, 1e-3));
  const double prior[2] = {0.0, 0.0}, weight[1] = {0.1};
  CHECK(dmpc_mhe_set_arrival_prior(l->mhe, prior, 2, weight, 1));
}

static void destroy(Loop *l) {
  dmpc_mhe_free(l->mhe);
  dmpc_estimator_free(l->estimator);
  dmpc_mpc_free(l->mpc);
  dmpc_plant_free(l->plant);
}

static Trace step(Loop *l, Carry *c, int t) {
  Trace trace;
  DmpcSolveInfo info = {.struct_size = sizeof info};
  double u[1];
  CHECK(dmpc_mpc_solve(l->mpc, c->x_hat, 2, c->theta, 2, c->u_prev, 1, u, 1, &info));
  /* The second sensor (a screen) is retracted every third step: its reading is masked. */
  const uint8_t valid[2] = {1, t % 3 != 1};
  const double y[2] = {0.2 + 0.05 * sin(t), valid[1] ? 0.1 * cos(t) : NAN};
  CHECK(dmpc_estimator_push_masked(l->estimator, c->x_hat, 2, u, 1, y, 2, valid, 2));
  CHECK(dmpc_estimate_theta(l->estimator, c->theta, 2, &info));
  CHECK(dmpc_mhe_push(l->mhe, u, 1, y, 2, valid, 2));
  double theta_mhe[2] = {c->theta[0], c->theta[1]};
  CHECK(dmpc_mhe_estimate(l->mhe, theta_mhe, 2, c->x_hat, 2, &info));
  c->u_prev[0] = u[0];
  trace.values[0] = u[0];
  memcpy(trace.values + 1, c->theta, sizeof c->theta);
  memcpy(trace.values + 3, c->x_hat, sizeof c->x_hat);
  CHECK(dmpc_mpc_plan(l->mpc, trace.values + 5, HORIZON));
  return trace;
}

/* Appends one snapshot to `file`, preceded by its size. */
static void save(FILE *file, DmpcStatus (*save_fn)(const void *, uint8_t *, size_t, size_t *),
                 const void *handle) {
  size_t n = 0;
  CHECK(save_fn(handle, NULL, 0, &n));
  uint8_t *blob = malloc(n);
  if (blob == NULL) abort();
  size_t written = 0;
  CHECK(save_fn(handle, blob, n, &written));
  if (fwrite(&written, sizeof written, 1, file) != 1 || fwrite(blob, 1, written, file) != written)
    abort();
  free(blob);
}

static uint8_t *load(FILE *file, size_t *n) {
  if (fread(n, sizeof *n, 1, file) != 1) abort();
  uint8_t *blob = malloc(*n);
  if (blob == NULL || fread(blob, 1, *n, file) != *n) abort();
  return blob;
}

/* The save functions take typed handles; these adapters give them one signature. */
static DmpcStatus save_mpc(const void *h, uint8_t *b, size_t c, size_t *w) {
  return dmpc_mpc_save(h, b, c, w);
}
static DmpcStatus save_estimator(const void *h, uint8_t *b, size_t c, size_t *w) {
  return dmpc_estimator_save(h, b, c, w);
}
static DmpcStatus save_mhe(const void *h, uint8_t *b, size_t c, size_t *w) {
  return dmpc_mhe_save(h, b, c, w);
}

int main(int argc, char **argv) {
  const char *path = argc > 1 ? argv[1] : "save_restore.snapshot";
  int failures = 0;
  Trace uninterrupted[2 * K];
  Carry start = {{0.0, 0.0}, {0.1, 0.3}, {0.0}};

  Loop a = create();
  configure(&a);
  Carry ca = start;
  for (int t = 0; t < 2 * K; t++) uninterrupted[t] = step(&a, &ca, t);
  destroy(&a);

  Loop b = create();
  configure(&b);
  Carry cb = start;
  for (int t = 0; t < K; t++) step(&b, &cb, t);
  FILE *file = fopen(path, "wb");
  if (file == NULL) {
    perror(path);
    return EXIT_FAILURE;
  }
  save(file, save_mpc, b.mpc);
  save(file, save_estimator, b.estimator);
  save(file, save_mhe, b.mhe);
  fclose(file);
  destroy(&b);

  /* The "restarted process": fresh objects, not configured, restored from the file. */
  Loop r = create();
  file = fopen(path, "rb");
  if (file == NULL) {
    perror(path);
    return EXIT_FAILURE;
  }
  size_t n_mpc, n_est, n_mhe;
  uint8_t *mpc_blob = load(file, &n_mpc);
  uint8_t *est_blob = load(file, &n_est);
  uint8_t *mhe_blob = load(file, &n_mhe);
  fclose(file);
  remove(path);

  /* Truncated and corrupted snapshots are refused with a message. */
  DmpcStatus s = dmpc_mpc_restore(r.mpc, mpc_blob, n_mpc - 1);
  char *message = last_error();
  if (s != DMPC_ERROR_INVALID_ARGUMENT || strstr(message, "truncated") == NULL) {
    fprintf(stderr, "a truncated snapshot gave %s: %s\n", dmpc_status_string(s), message);
    failures++;
  }
  free(message);
  mpc_blob[n_mpc / 2] ^= 0x20;
  s = dmpc_mpc_restore(r.mpc, mpc_blob, n_mpc);
  message = last_error();
  if (s != DMPC_ERROR_INVALID_ARGUMENT || strstr(message, "corrupted") == NULL) {
    fprintf(stderr, "a corrupted snapshot gave %s: %s\n", dmpc_status_string(s), message);
    failures++;
  }
  free(message);
  mpc_blob[n_mpc / 2] ^= 0x20;

  CHECK(dmpc_mpc_restore(r.mpc, mpc_blob, n_mpc));
  CHECK(dmpc_estimator_restore(r.estimator, est_blob, n_est));
  CHECK(dmpc_mhe_restore(r.mhe, mhe_blob, n_mhe));
  free(mpc_blob);
  free(est_blob);
  free(mhe_blob);
  for (int t = K; t < 2 * K; t++) {
    Trace got = step(&r, &cb, t);
    if (memcmp(&got, &uninterrupted[t], sizeof got) != 0) {
      fprintf(stderr, "step %d after the restore differs from the uninterrupted loop\n", t);
      failures++;
    }
  }
  destroy(&r);
  printf("save_restore: %d steps, snapshot sizes %zu + %zu + %zu bytes, restored loop %s\n",
         2 * K, n_mpc, n_est, n_mhe, failures ? "DIFFERS" : "bit-identical");
  return failures ? EXIT_FAILURE : EXIT_SUCCESS;
}
