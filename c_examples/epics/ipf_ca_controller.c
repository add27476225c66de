/* The paper's IPF closed loop (Sec. VI) as an EPICS Channel Access client: diffmpc's MPC and
 * expanding-window estimator drive the 7 quadrupoles of a machine it reaches only through PVs
 * (c_examples/epics/ipf_ioc.py serves a simulated one). Constants and objectives are those of
 * c_examples/ipf_mpc.c; the estimate starts from the plant's nominal beam, as a control room's
 * would, while the machine's true beam is off nominal.
 *
 * Each step t: put the 7 setpoints u_t ({P}:Qj:SP), wait for {P}:COUNTER to tick with readbacks
 * equal to u_t, read the 8 sizes y_t and the 4 screens' IN flags ({P}:SCR_?:IN), push (u_t, y_t)
 * into the estimator with a retracted screen's 2 sizes masked, re-estimate theta and solve the
 * MPC from u_t for u_{t+1}.
 *
 * Every wait has a deadline; the controller never hangs on a dead IOC. Exit codes:
 *   0 loop done (and --check held)      1 --check failed, or a library call failed
 *   2 usage                             3 IOC not reachable (PVs did not connect)
 *   4 IOC lost mid-run (disconnect)     5 IOC connected but no new reading in time, or it
 *                                         refused a put or a read
 *
 * Usage: ipf_ca_controller [--prefix P] [--variant paper|diffmpc] [--steps N]
 *          [--connect-timeout S] [--reading-timeout S] [--csv PATH] [--check]
 *          [--check-beam f1,f2,f3,f4] [--theta-tol REL] [--theta-sigmas K] [--target-tol-mm MM]
 *   --check-beam  the machine's true beam as factors of the nominal one (only to report and
 *                 check the estimate's error; the controller does not use it)
 */
#define _POSIX_C_SOURCE 200809L /* clock_gettime */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <cadef.h>
#include <epicsEvent.h>
#include <epicsMutex.h>

#include <diffmpc.h>

#define MAX_STEPS 64
#define NU 7
#define NY 8
#define NTHETA 4
#define HORIZON 5
#define NSCREEN 4
#define NPV (NU + NU + NY + NSCREEN + 1) /* setpoints, readbacks, sizes, screen flags, counter */

enum { EXIT_CHECK = 1, EXIT_USAGE = 2, EXIT_NO_IOC = 3, EXIT_IOC_LOST = 4, EXIT_NO_READING = 5 };

/* From c_examples/ipf_mpc.c (data/ipf/experiment.json); references and bounds in metres, the
 * output_scale of 1000 only conditions the loss (SPEC §2). */
static const double THETA_MIN[NTHETA] = {1e-4, 1e-5, 1e-4, 1e-5};
static const double THETA_MAX[NTHETA] = {0.05, 0.01, 0.05, 0.01};
static const double U_MIN = -4.0, U_MAX = 4.0, DU_MAX = 0.1;
static const double LIMIT_MM = 14.0, TARGET_MM = 10.0;
static const char *OBJECTIVE =
    "{\"output_scale\": 1000.0, \"terms\": ["
    "{\"type\": \"track\", \"outputs\": [6, 7], \"reference\": [0.01, 0.01], \"weight\": 1.0},"
    "{\"type\": \"smooth\", \"weight\": 1e-4},"
    "{\"type\": \"soft_upper\", \"outputs\": \"all\", \"bound\": 0.014, \"weight\": 1.0}]}";
static const char *OBJECTIVE_HARD =
    "{\"output_scale\": 1000.0, \"terms\": ["
    "{\"type\": \"track\", \"outputs\": [6, 7], \"reference\": [0.01, 0.01], \"weight\": 1.0},"
    "{\"type\": \"smooth\", \"weight\": 1e-4},"
    "{\"type\": \"hard_upper\", \"outputs\": \"all\", \"bound\": 0.0139}]}";

typedef struct {
  const char *name;
  const char *description;
  uint32_t mpc_solver;
  size_t mpc_iterations;
  uint32_t estimator_solver;
  size_t estimator_iterations;
} Variant;

static const Variant VARIANTS[2] = {
    {"paper", "projected Adam MPC, soft 14 mm hinge; Adam estimator", DMPC_MPC_PROJECTED_ADAM, 50,
     DMPC_ESTIMATOR_ADAM, 50},
    {"diffmpc", "quasi-Newton MPC, hard 13.9 mm limit; Levenberg-Marquardt estimator",
     DMPC_MPC_PROJECTED_QUASI_NEWTON, 100, DMPC_ESTIMATOR_LEVENBERG_MARQUARDT, 20},
};

static const char *SCREENS[NY] = {"SX_A", "SY_A", "SX_B", "SY_B", "SX_C", "SY_C", "SX_D", "SY_D"};

/* ------------------------------------------------------------------------------------------ */
/* Channel Access: callbacks run on libca's own thread (preemptive mode) and report through this
 * struct under its mutex; the main thread waits on `wake` with a deadline. */

typedef struct {
  epicsMutexId lock;
  epicsEventId wake;
  chid pv[NPV];
  int connected;     /* channels up now */
  int all_connected; /* set once every channel was up */
  int lost;          /* a channel went down after that */
  char lost_name[128];
  long counter; /* latest {P}:COUNTER from the subscription */
  int counter_seen;
  int puts_done, put_failures;
  int gets_done, get_failures;
} Link;

static Link link_state;

static chid *setpoint_pv(int j) { return &link_state.pv[j]; }
static chid *readback_pv(int j) { return &link_state.pv[NU + j]; }
static chid *size_pv(int i) { return &link_state.pv[2 * NU + i]; }
static chid *screen_pv(int s) { return &link_state.pv[2 * NU + NY + s]; }
static chid *counter_pv(void) { return &link_state.pv[2 * NU + NY + NSCREEN]; }

/* Called with the lock held. */
static void mark_lost(chid channel) {
  if (link_state.all_connected && !link_state.lost) {
    link_state.lost = 1;
    snprintf(link_state.lost_name, sizeof link_state.lost_name, "%s", ca_name(channel));
  }
}

static void on_connection(struct connection_handler_args args) {
  epicsMutexMustLock(link_state.lock);
  if (args.op == CA_OP_CONN_UP) {
    if (++link_state.connected == NPV) link_state.all_connected = 1;
  } else {
    link_state.connected--;
    mark_lost(args.chid);
  }
  epicsMutexUnlock(link_state.lock);
  epicsEventSignal(link_state.wake);
}

static void on_counter(struct event_handler_args args) {
  if (args.status != ECA_NORMAL || args.dbr == NULL) return;
  epicsMutexMustLock(link_state.lock);
  link_state.counter = *(const dbr_long_t *)args.dbr;
  link_state.counter_seen = 1;
  epicsMutexUnlock(link_state.lock);
  epicsEventSignal(link_state.wake);
}

static void on_put(struct event_handler_args args) {
  epicsMutexMustLock(link_state.lock);
  link_state.puts_done++;
  if (args.status == ECA_DISCONN) mark_lost(args.chid);
  else if (args.status != ECA_NORMAL) link_state.put_failures++;
  epicsMutexUnlock(link_state.lock);
  epicsEventSignal(link_state.wake);
}

/* Gets deliver into the double the request's user pointer names. */
static void on_get(struct event_handler_args args) {
  epicsMutexMustLock(link_state.lock);
  if (args.status == ECA_NORMAL && args.dbr != NULL && args.type == DBR_DOUBLE)
    *(double *)args.usr = *(const double *)args.dbr;
  else if (args.status == ECA_DISCONN)
    mark_lost(args.chid);
  else
    link_state.get_failures++;
  link_state.gets_done++;
  epicsMutexUnlock(link_state.lock);
  epicsEventSignal(link_state.wake);
}

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

static void die_lost(void) {
  fprintf(stderr,
          "ipf_ca_controller: lost the IOC mid-run: channel %s disconnected; stopping without "
          "further puts (exit %d)\n",
          link_state.lost_name, EXIT_IOC_LOST);
  exit(EXIT_IOC_LOST);
}

typedef int (*Predicate)(const Link *, long);

/* Waits until `done(link, arg)` holds (returns 1) or the deadline passes (returns 0); exits at
 * once if the IOC is lost meanwhile. */
static int wait_for(Predicate done, long arg, double deadline) {
  for (;;) {
    epicsMutexMustLock(link_state.lock);
    int lost = link_state.lost, ok = done(&link_state, arg);
    epicsMutexUnlock(link_state.lock);
    if (lost) die_lost();
    if (ok) return 1;
    double left = deadline - now_s();
    if (left <= 0) return 0;
    epicsEventWaitWithTimeout(link_state.wake, left);
  }
}

static int all_up(const Link *l, long unused) { return (void)unused, l->all_connected; }
static int puts_finished(const Link *l, long n) { return l->puts_done >= n; }
static int gets_finished(const Link *l, long n) { return l->gets_done >= n; }
static int counter_seen(const Link *l, long unused) { return (void)unused, l->counter_seen; }
static int counter_beyond(const Link *l, long c) { return l->counter_seen && l->counter > c; }

/* A request libca refuses once the loop runs means the circuit is gone (ECA_DISCONN), even when
 * the disconnect callback has not arrived yet. */
static void ca_check(int status, const char *what, const char *pv) {
  if (status == ECA_NORMAL) return;
  if (link_state.lost) die_lost();
  fprintf(stderr, "ipf_ca_controller: lost the IOC mid-run: %s %s failed: %s (exit %d)\n", what, pv,
          ca_message(status), EXIT_IOC_LOST);
  exit(EXIT_IOC_LOST);
}

static const char *env_or(const char *name, const char *fallback) {
  const char *v = getenv(name);
  return v != NULL && *v ? v : fallback;
}

static void connect_all(const char *prefix, double timeout_s) {
  link_state.lock = epicsMutexMustCreate();
  link_state.wake = epicsEventMustCreate(epicsEventEmpty);
  if (ca_context_create(ca_enable_preemptive_callback) != ECA_NORMAL) {
    fprintf(stderr, "ipf_ca_controller: cannot create a Channel Access context\n");
    exit(EXIT_NO_IOC);
  }
  char names[NPV][64];
  for (int j = 0; j < NU; j++) {
    snprintf(names[j], sizeof names[j], "%s:Q%d:SP", prefix, j + 1);
    snprintf(names[NU + j], sizeof names[0], "%s:Q%d:RB", prefix, j + 1);
  }
  for (int i = 0; i < NY; i++) snprintf(names[2 * NU + i], sizeof names[0], "%s:%s", prefix, SCREENS[i]);
  for (int s = 0; s < NSCREEN; s++) snprintf(names[2 * NU + NY + s], sizeof names[0], "%s:SCR_%c:IN", prefix, 'A' + s);
  snprintf(names[2 * NU + NY + NSCREEN], sizeof names[0], "%s:COUNTER", prefix);
  for (int k = 0; k < NPV; k++)
    ca_check(ca_create_channel(names[k], on_connection, NULL, CA_PRIORITY_DEFAULT, &link_state.pv[k]),
             "create channel", names[k]);
  ca_flush_io();
  if (!wait_for(all_up, 0, now_s() + timeout_s)) {
    int missing = 0;
    const char *first = NULL;
    for (int k = 0; k < NPV; k++)
      if (ca_state(link_state.pv[k]) != cs_conn) missing++, first = first ? first : names[k];
    fprintf(stderr,
            "ipf_ca_controller: no IOC answered: %d of %d PVs (first %s) did not connect within "
            "%.1f s (EPICS_CA_ADDR_LIST=%s, EPICS_CA_SERVER_PORT=%s); is the IOC running? (exit %d)\n",
            missing, NPV, first ? first : "?", timeout_s, env_or("EPICS_CA_ADDR_LIST", "(unset)"),
            env_or("EPICS_CA_SERVER_PORT", "5064"), EXIT_NO_IOC);
    exit(EXIT_NO_IOC);
  }
  ca_check(ca_create_subscription(DBR_LONG, 1, *counter_pv(), DBE_VALUE, on_counter, NULL, NULL),
           "subscribe", names[2 * NU + NY + NSCREEN]);
  ca_flush_io();
  /* The first update carries the current count: the first step must wait for a later one. */
  if (!wait_for(counter_seen, 0, now_s() + timeout_s)) {
    fprintf(stderr, "ipf_ca_controller: %s sent no value within %.1f s (exit %d)\n", names[2 * NU + NY + NSCREEN],
            timeout_s, EXIT_NO_READING);
    exit(EXIT_NO_READING);
  }
}

/* Reads the latest readbacks, sizes and screen flags (one batch of gets). */
static void read_machine(double rb[NU], double y[NY], double in[NSCREEN], double deadline) {
  epicsMutexMustLock(link_state.lock);
  link_state.gets_done = link_state.get_failures = 0;
  epicsMutexUnlock(link_state.lock);
  for (int j = 0; j < NU; j++)
    ca_check(ca_array_get_callback(DBR_DOUBLE, 1, *readback_pv(j), on_get, &rb[j]), "get", ca_name(*readback_pv(j)));
  for (int i = 0; i < NY; i++)
    ca_check(ca_array_get_callback(DBR_DOUBLE, 1, *size_pv(i), on_get, &y[i]), "get", ca_name(*size_pv(i)));
  for (int s = 0; s < NSCREEN; s++)
    ca_check(ca_array_get_callback(DBR_DOUBLE, 1, *screen_pv(s), on_get, &in[s]), "get", ca_name(*screen_pv(s)));
  ca_flush_io();
  if (!wait_for(gets_finished, NU + NY + NSCREEN, deadline)) {
    fprintf(stderr, "ipf_ca_controller: the IOC stopped answering: no reply to the reads in time (exit %d)\n", EXIT_NO_READING);
    exit(EXIT_NO_READING);
  }
  if (link_state.get_failures) {
    fprintf(stderr, "ipf_ca_controller: the IOC refused %d reads (exit %d)\n", link_state.get_failures,
            EXIT_NO_READING);
    exit(EXIT_NO_READING);
  }
}

/* One machine step: apply u, then return the first reading taken with exactly u applied, and
 * which of its sizes are real readings (valid[i] = 0: the screen was retracted, its PV holds an
 * old value). */
static void apply_and_measure(const double u[NU], double y[NY], uint8_t valid[NY], double timeout_s) {
  double deadline = now_s() + timeout_s, value[NU];
  epicsMutexMustLock(link_state.lock);
  long before = link_state.counter;
  link_state.puts_done = link_state.put_failures = 0;
  epicsMutexUnlock(link_state.lock);
  for (int j = 0; j < NU; j++) {
    value[j] = u[j];
    ca_check(ca_array_put_callback(DBR_DOUBLE, 1, *setpoint_pv(j), &value[j], on_put, NULL), "put",
             ca_name(*setpoint_pv(j)));
  }
  ca_flush_io();
  if (!wait_for(puts_finished, NU, deadline)) {
    fprintf(stderr, "ipf_ca_controller: the IOC stopped answering: the setpoint puts did not complete in %.1f s (exit %d)\n",
            timeout_s, EXIT_NO_READING);
    exit(EXIT_NO_READING);
  }
  if (link_state.put_failures) {
    fprintf(stderr, "ipf_ca_controller: the IOC refused %d setpoint puts (exit %d)\n", link_state.put_failures,
            EXIT_NO_READING);
    exit(EXIT_NO_READING);
  }
  for (;;) {
    if (!wait_for(counter_beyond, before, deadline)) {
      fprintf(stderr,
              "ipf_ca_controller: the IOC stopped answering: %s did not tick within %.1f s after the "
              "setpoints were put (exit %d)\n",
              ca_name(*counter_pv()), timeout_s, EXIT_NO_READING);
      exit(EXIT_NO_READING);
    }
    epicsMutexMustLock(link_state.lock);
    before = link_state.counter;
    epicsMutexUnlock(link_state.lock);
    double rb[NU], in[NSCREEN];
    read_machine(rb, y, in, deadline);
    for (int i = 0; i < NY; i++) valid[i] = in[i / 2] != 0.0;
    /* A reading of other setpoints (another client wrote meanwhile, or an IOC that reads before
     * all 7 puts landed) does not count: wait for the next. DBR_DOUBLE carries the setpoint
     * exactly, so equality is the test. */
    int applied = 1;
    for (int j = 0; j < NU; j++) applied &= rb[j] == u[j];
    if (applied) return;
  }
}

/* ------------------------------------------------------------------------------------------ */
/* diffmpc */

static void library_failed(const char *what, DmpcStatus status) {
  size_t n = dmpc_last_error_message(NULL, 0);
  char *message = malloc(n + 1);
  if (message != NULL) dmpc_last_error_message(message, n + 1);
  fprintf(stderr, "ipf_ca_controller: %s failed with %s: %s\n", what, dmpc_status_string(status),
          message ? message : "(no memory for the message)");
  free(message);
  exit(EXIT_CHECK);
}

#define CHECK(call)                                          \
  do {                                                       \
    DmpcStatus check_status_ = (call);                       \
    if (check_status_ != DMPC_OK) library_failed(#call, check_status_); \
  } while (0)

typedef struct {
  double u[MAX_STEPS][NU];
  double y_mm[MAX_STEPS][NY];
  double theta[MAX_STEPS][NTHETA];
  double theta_error[MAX_STEPS]; /* max relative error of theta-hat after the step's update */
  double ms_library[MAX_STEPS];  /* estimator push + estimate + MPC solve */
  double ms_machine[MAX_STEPS];  /* puts, IOC reading, gets */
  double theta_se[NTHETA];       /* standard errors at the final estimate */
  double theta_true[NTHETA];     /* the machine's beam, from --check-beam (else nominal) */
} Run;

typedef struct {
  const char *prefix, *csv;
  const Variant *variant;
  int steps, check, have_beam;
  double connect_timeout_s, reading_timeout_s, theta_tol, theta_sigmas, target_tol_mm;
  double beam_factors[NTHETA];
} Options;

static void run_loop(const Options *o, Run *run) {
  const Variant *v = o->variant;
  DmpcPlant *model = NULL;
  CHECK(dmpc_plant_create_default("ipf", &model));
  DmpcDims dims;
  CHECK(dmpc_plant_dims(model, &dims));
  if (dims.nu != NU || dims.ny != NY || dims.ntheta != NTHETA || dims.nx != 0) {
    fprintf(stderr, "ipf_ca_controller: unexpected ipf dimensions\n");
    exit(EXIT_CHECK);
  }
  double theta_nominal[NTHETA], theta_true[NTHETA];
  CHECK(dmpc_plant_nominal_theta(model, theta_nominal, NTHETA));
  for (int i = 0; i < NTHETA; i++) theta_true[i] = theta_nominal[i] * o->beam_factors[i];
  memcpy(run->theta_true, theta_true, sizeof theta_true);

  DmpcMpcOptions mpc_options;
  CHECK(dmpc_mpc_options_default(&mpc_options));
  mpc_options.horizon = HORIZON;
  mpc_options.solver = v->mpc_solver;
  mpc_options.max_iterations = v->mpc_iterations;
  mpc_options.learning_rate = 1e-2;
  DmpcMpc *mpc = NULL;
  CHECK(dmpc_mpc_create(model, &mpc_options, v->mpc_solver == DMPC_MPC_PROJECTED_ADAM ? OBJECTIVE : OBJECTIVE_HARD,
                        &mpc));
  double u_min[NU], u_max[NU], du_max[NU];
  for (int j = 0; j < NU; j++) u_min[j] = U_MIN, u_max[j] = U_MAX, du_max[j] = DU_MAX;
  CHECK(dmpc_mpc_set_bounds(mpc, u_min, u_max, NU, du_max, NU));

  DmpcEstimatorOptions est_options;
  CHECK(dmpc_estimator_options_default(&est_options));
  est_options.window = 0; /* expanding: all records so far */
  est_options.solver = v->estimator_solver;
  est_options.max_iterations = v->estimator_iterations;
  est_options.learning_rate = 1e-3;
  est_options.output_scale = 1000.0;
  DmpcEstimator *estimator = NULL;
  CHECK(dmpc_estimator_create(model, &est_options, &estimator));
  CHECK(dmpc_estimator_set_bounds(estimator, THETA_MIN, THETA_MAX, NTHETA));
  /* The paper's Adam works on theta / theta_guess; the guess here is the nominal beam. */
  uint32_t kinds[NTHETA] = {DMPC_REPARAM_SCALE, DMPC_REPARAM_SCALE, DMPC_REPARAM_SCALE, DMPC_REPARAM_SCALE};
  CHECK(dmpc_estimator_set_reparameterization(estimator, kinds, NTHETA, theta_nominal, NTHETA));

  double u[NU], theta_hat[NTHETA], y[NY];
  CHECK(dmpc_plant_nominal_input(model, u, NU)); /* u_initial = the lattice's settings */
  memcpy(theta_hat, theta_nominal, sizeof theta_hat);
  for (int t = 0; t < o->steps; t++) {
    double start = now_s();
    uint8_t valid[NY];
    apply_and_measure(u, y, valid, o->reading_timeout_s);
    double measured = now_s();
    /* A retracted screen's sizes are masked: the estimator fits the readings that exist. */
    CHECK(dmpc_estimator_push_masked(estimator, NULL, 0, u, NU, y, NY, valid, NY));
    DmpcSolveInfo est_info = {.struct_size = sizeof est_info};
    CHECK(dmpc_estimate_theta(estimator, theta_hat, NTHETA, &est_info));
    DmpcSolveInfo mpc_info = {.struct_size = sizeof mpc_info};
    double u_next[NU];
    CHECK(dmpc_mpc_solve(mpc, NULL, 0, theta_hat, NTHETA, u, NU, u_next, NU, &mpc_info));
    run->ms_machine[t] = 1e3 * (measured - start);
    run->ms_library[t] = 1e3 * (now_s() - measured);

    memcpy(run->u[t], u, sizeof u);
    for (int i = 0; i < NY; i++) run->y_mm[t][i] = valid[i] ? 1e3 * y[i] : NAN;
    for (int s = 0; s < NSCREEN; s++)
      if (!valid[2 * s]) printf("step %d: screen %c retracted, its 2 sizes masked in the estimator\n", t, 'A' + s);
    memcpy(run->theta[t], theta_hat, sizeof theta_hat);
    double err = 0;
    for (int i = 0; i < NTHETA; i++) err = fmax(err, fabs(theta_hat[i] / theta_true[i] - 1));
    run->theta_error[t] = err;
    memcpy(u, u_next, sizeof u);
  }
  CHECK(dmpc_estimator_standard_errors(estimator, theta_hat, NTHETA, run->theta_se, NTHETA));
  dmpc_estimator_free(estimator);
  dmpc_mpc_free(mpc);
  dmpc_plant_free(model);
}

/* ------------------------------------------------------------------------------------------ */

/* The first step from which every size stays below the 14 mm aperture limit (-1: never). */
static int first_feasible_step(const Run *r, int steps) {
  for (int t = 0; t < steps; t++) {
    int ok = 1;
    for (int s = t; s < steps && ok; s++)
      for (int i = 0; i < NY; i++) ok &= !(r->y_mm[s][i] >= LIMIT_MM); /* NaN: not measured */
    if (ok) return t;
  }
  return -1;
}

static void print_table(const Options *o, const Run *r) {
  printf("\n### %s: %s\n\n", o->variant->name, o->variant->description);
  printf("| step | sx_a | sy_a | sx_b | sy_b | sx_c | sy_c | sx_d | sy_d | Q1..Q7 [1/m^2] | theta err | ms lib | ms CA+IOC |\n");
  printf("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|\n");
  for (int t = 0; t < o->steps; t++) {
    printf("| %d |", t);
    for (int i = 0; i < NY; i++) {
      if (isnan(r->y_mm[t][i]))
        printf(" (out) |"); /* a retracted screen */
      else
        printf(" %.2f |", r->y_mm[t][i]);
    }
    printf(" ");
    for (int j = 0; j < NU; j++) printf("%s%.3f", j ? " " : "", r->u[t][j]);
    if (o->have_beam)
      printf(" | %.2f %% |", 100 * r->theta_error[t]);
    else
      printf(" | n/a |");
    printf(" %.2f | %.2f |\n", r->ms_library[t], r->ms_machine[t]);
  }
  double lib = 0, machine = 0;
  for (int t = 0; t < o->steps; t++) lib += r->ms_library[t], machine += r->ms_machine[t];
  printf("\nsizes in mm (measured, with the machine's noise); theta err = max_i |theta_hat_i / theta_true_i - 1|\n");
  printf("mean per step: %.2f ms in the library, %.2f ms in Channel Access and the IOC\n", lib / o->steps,
         machine / o->steps);
  printf("all 8 sizes below %.0f mm from step %d on\n", LIMIT_MM, first_feasible_step(r, o->steps));
  const double *th = r->theta[o->steps - 1];
  printf("final theta_hat = [%.6g, %.6g, %.6g, %.6g] +- [%.2g, %.2g, %.2g, %.2g] (1 sigma, Gauss-Newton)\n", th[0],
         th[1], th[2], th[3], r->theta_se[0], r->theta_se[1], r->theta_se[2], r->theta_se[3]);
  if (o->have_beam) {
    printf("true beam       = [%.6g, %.6g, %.6g, %.6g]; theta_hat - true in standard errors:", r->theta_true[0],
           r->theta_true[1], r->theta_true[2], r->theta_true[3]);
    for (int i = 0; i < NTHETA; i++) printf(" %+.1f", (th[i] - r->theta_true[i]) / r->theta_se[i]);
    printf("\n");
  }
}

static void write_csv(const Options *o, const Run *r) {
  FILE *f = fopen(o->csv, "w");
  if (f == NULL) {
    perror(o->csv);
    exit(EXIT_CHECK);
  }
  fprintf(f, "step");
  for (int j = 1; j <= NU; j++) fprintf(f, ",u_Q%d", j);
  for (int i = 0; i < NY; i++) fprintf(f, ",%s_mm", SCREENS[i]);
  fprintf(f, ",sigma_x,sigma_px,sigma_y,sigma_py,theta_rel_error,ms_library,ms_ca_ioc\n");
  for (int t = 0; t < o->steps; t++) {
    fprintf(f, "%d", t);
    for (int j = 0; j < NU; j++) fprintf(f, ",%.17g", r->u[t][j]);
    for (int i = 0; i < NY; i++) fprintf(f, ",%.17g", r->y_mm[t][i]);
    for (int i = 0; i < NTHETA; i++) fprintf(f, ",%.17g", r->theta[t][i]);
    fprintf(f, ",%.6e,%.4f,%.4f\n", r->theta_error[t], r->ms_library[t], r->ms_machine[t]);
  }
  fclose(f);
}

static int check_run(const Options *o, const Run *r) {
  int ok = 1, last = o->steps - 1;
  for (int i = 6; i < NY; i++) {
    double miss = fabs(r->y_mm[last][i] - TARGET_MM);
    if (miss > o->target_tol_mm)
      ok = 0, fprintf(stderr, "check: %s ends %.3f mm from the %.0f mm set point (tolerance %.2f mm)\n", SCREENS[i],
                      miss, TARGET_MM, o->target_tol_mm);
  }
  if (o->have_beam && r->theta_error[last] > o->theta_tol)
    ok = 0, fprintf(stderr, "check: theta-hat %.2f %% off the true beam (tolerance %.2f %%)\n",
                    100 * r->theta_error[last], 100 * o->theta_tol);
  /* And consistent with its own error bars: each component within K standard errors. */
  for (int i = 0; o->have_beam && i < NTHETA; i++) {
    double z = fabs(r->theta[last][i] - r->theta_true[i]) / r->theta_se[i];
    if (!(z <= o->theta_sigmas))
      ok = 0, fprintf(stderr, "check: theta-hat[%d] is %.1f standard errors off the true beam (tolerance %.1f)\n",
                      i, z, o->theta_sigmas);
  }
  if (ok)
    printf("check: sigma_d within %.2f mm of %.0f mm%s\n", o->target_tol_mm, TARGET_MM,
           o->have_beam ? ", theta-hat within tolerance (relative and in standard errors) of the true beam" : "");
  return ok;
}

static void usage(const char *argv0) {
  fprintf(stderr,
          "usage: %s [--prefix P] [--variant paper|diffmpc] [--steps N] [--connect-timeout S]\n"
          "          [--reading-timeout S] [--csv PATH] [--check] [--check-beam f1,f2,f3,f4]\n"
          "          [--theta-tol REL] [--theta-sigmas K] [--target-tol-mm MM]\n",
          argv0);
  exit(EXIT_USAGE);
}

static Options parse(int argc, char **argv) {
  Options o = {.prefix = "IPF", .variant = &VARIANTS[1], .steps = 11, .connect_timeout_s = 3.0,
               .reading_timeout_s = 5.0, .theta_tol = 0.05, .theta_sigmas = 4.0, .target_tol_mm = 0.5,
               .beam_factors = {1, 1, 1, 1}};
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i], *next = i + 1 < argc ? argv[i + 1] : NULL;
    if (next == NULL && strcmp(a, "--check") != 0) usage(argv[0]);
    if (strcmp(a, "--prefix") == 0) o.prefix = argv[++i];
    else if (strcmp(a, "--variant") == 0) {
      const char *name = argv[++i];
      o.variant = strcmp(name, "paper") == 0 ? &VARIANTS[0] : strcmp(name, "diffmpc") == 0 ? &VARIANTS[1] : NULL;
      if (o.variant == NULL) usage(argv[0]);
    } else if (strcmp(a, "--steps") == 0) o.steps = atoi(argv[++i]);
    else if (strcmp(a, "--connect-timeout") == 0) o.connect_timeout_s = atof(argv[++i]);
    else if (strcmp(a, "--reading-timeout") == 0) o.reading_timeout_s = atof(argv[++i]);
    else if (strcmp(a, "--csv") == 0) o.csv = argv[++i];
    else if (strcmp(a, "--check") == 0) o.check = 1;
    else if (strcmp(a, "--theta-tol") == 0) o.theta_tol = atof(argv[++i]);
    else if (strcmp(a, "--theta-sigmas") == 0) o.theta_sigmas = atof(argv[++i]);
    else if (strcmp(a, "--target-tol-mm") == 0) o.target_tol_mm = atof(argv[++i]);
    else if (strcmp(a, "--check-beam") == 0) {
      double *f = o.beam_factors;
      if (sscanf(argv[++i], "%lf,%lf,%lf,%lf", &f[0], &f[1], &f[2], &f[3]) != 4) usage(argv[0]);
      o.have_beam = 1;
    } else usage(argv[0]);
  }
  if (o.steps < 1 || o.steps > MAX_STEPS || !(o.connect_timeout_s > 0) || !(o.reading_timeout_s > 0)) usage(argv[0]);
  return o;
}

int main(int argc, char **argv) {
  Options o = parse(argc, argv);
  connect_all(o.prefix, o.connect_timeout_s);
  static Run run;
  run_loop(&o, &run);
  print_table(&o, &run);
  if (o.csv != NULL) write_csv(&o, &run);
  int ok = !o.check || check_run(&o, &run);
  for (int k = 0; k < NPV; k++) ca_clear_channel(link_state.pv[k]); /* also ends the subscription */
  ca_context_destroy();
  epicsEventDestroy(link_state.wake);
  epicsMutexDestroy(link_state.lock);
  return ok ? EXIT_SUCCESS : EXIT_CHECK;
}
