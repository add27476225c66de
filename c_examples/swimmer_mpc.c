/* The paper's fluid experiment (Sec. V) through the C ABI: joint gait optimisation and viscosity
 * estimation for the swimmer. The true plant runs with eta_true = 1e-3; the MPC and the estimator
 * work on a model with eta-hat (theta = log eta), starting from 2 eta_true. Each cycle the MPC
 * takes a few gradient steps on the 4M gait coefficients to maximise E = P_thrust / P_osc over the
 * second of two planned periods, both periods are committed to the true plant, and (state, gait,
 * measured powers) is recorded; every M cycles the estimator steps log eta over the last W
 * records. One line per cycle; progress of the long plant steps on stderr; CSV (after every cycle)
 * from which `python -m diffmpc.plots DIR` draws the paper's figure: (a) E per cycle with its
 * 5-point centred moving average and the offline reference, (b) eta-hat and eta_true, (c) the
 * power-prediction residual on a log axis.
 *
 * Usage: swimmer_mpc [--plant swimmer|swimmer-small | --grid N [--dt DT]] [--cycles N]
 *                    [--variant paper-adam|paper-backtracking|diffmpc] [--gait-steps S]
 *                    [--eta-rate R] [--estimate-every M] [--window W] [--offline K]
 *                    [--out DIR] [--check] [--quiet]
 *   --grid N      the small swimmer on an N x N grid with h = 0.1 m (box N/10 m; 64 = swimmer-small)
 *   --offline K   first run K gradient steps on the gait with eta known (the dashed reference,
 *                 written to swimmer_<variant>_offline.csv)
 *   --check       exit non-zero unless eta-hat ends within 1% of eta_true and the last residual
 *                 is below 1e-3 of P_osc (used by CTest)
 */
#define _POSIX_C_SOURCE 200809L /* clock_gettime */
#include <math.h>
#include <string.h>
#include <time.h>

#include "common.h"

#define MAX_CYCLES 512
#define MAX_NU 64
#define NY 2
static const double ETA_TRUE = 1e-3;
static const char *EFFICIENCY = "{\"terms\":[{\"type\":\"ratio\",\"num\":0,\"den\":1,\"maximize\":true}]}";

typedef struct {
  int n;
  double e[MAX_CYCLES], p_thrust[MAX_CYCLES], p_osc[MAX_CYCLES], eta_hat[MAX_CYCLES], eta_used[MAX_CYCLES];
  double residual[MAX_CYCLES][NY], seconds[MAX_CYCLES];
  int estimated[MAX_CYCLES];
} Run;

/* The progress line of the long plant operations: which cycle, which phase, and which pass of
 * the plant within the phase (an MPC gait step is a forward pass and a gradient pass). */
typedef struct {
  const char *what;
  int last_percent;
  int quiet;
  int passes; /* plant operations seen in this phase: a new one starts when the fraction drops */
} Progress;

static int on_progress(double fraction, void *user_data) {
  Progress *p = user_data;
  int percent = (int)(100 * fraction);
  if (percent < p->last_percent || p->passes == 0) p->passes++;
  if (!p->quiet && (percent / 10 != p->last_percent / 10 || percent < p->last_percent)) {
    fprintf(stderr, "\r  %-44s pass %2d %3d%%", p->what, p->passes, percent);
    fflush(stderr);
  }
  p->last_percent = percent;
  return 1; /* never cancel */
}

/* The MPC's own progress (after each gradient evaluation: fraction = k / max_iterations) names
 * the iteration in the MPC phase's label, which the plant's progress line prints. */
typedef struct {
  char *label;
  size_t label_size;
  int cycle, cycles, max_iterations;
} MpcProgress;

static int on_mpc_progress(double fraction, void *user_data) {
  MpcProgress *m = user_data;
  int done = (int)lround(fraction * m->max_iterations);
  int next = done < m->max_iterations ? done + 1 : m->max_iterations;
  snprintf(m->label, m->label_size, "cycle %d/%d: MPC iteration %d/%d", m->cycle, m->cycles, next,
           m->max_iterations);
  return 1; /* never cancel */
}

static void begin_phase(Progress *p, const char *what) {
  p->what = what;
  p->last_percent = -1;
  p->passes = 0;
}

static double now_s(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

/* The small swimmer scaled to an N x N grid at h = 0.1 m: the foil and its marker spacing (about
 * h/2) stay the same, the box grows with N. */
static void grid_config(int n, double dt, char *buf, size_t len) {
  double l = 0.1 * n;
  snprintf(buf, len,
           "{\"kind\": \"swimmer\", \"grid\": {\"nx\": %d, \"ny\": %d, \"lx\": %.17g, \"ly\": %.17g},"
           " \"dt\": %.17g, \"background_velocity\": 1.0,"
           " \"rheology\": {\"model\": \"newtonian\", \"viscosity\": 1e-3},"
           " \"body\": {\"semi_major\": 0.5, \"semi_minor\": 0.06, \"center\": [%.17g, %.17g], \"markers\": 42},"
           " \"gait\": {\"frequency\": 0.5, \"modes\": 6, \"phase_lag\": 1.5707963267948966, \"pitch_offset\": 0.0,"
           " \"initial\": {\"pitch_sin\": [0.2], \"heave_sin\": [0.25]}},"
           " \"periods_per_step\": 2, \"measure_periods\": 1, \"warmup_periods\": 1,"
           " \"advection\": \"van_leer\", \"inputs\": \"gait\", \"parameters\": [\"rheology.log_viscosity\"]}",
           n, n, l, l, dt, 0.3125 * l, 0.5 * l);
}

/* Pitch coefficients (first half of u) and heave coefficients (second half) learn at different
 * rates (paper: 1.5-2e-2 and 3-4e-3). */
static void gait_rates(size_t nu, double *rates) {
  for (size_t j = 0; j < nu; j++) rates[j] = j < nu / 2 ? 2e-2 : 4e-3;
}

static DmpcMpc *make_mpc(const DmpcPlant *model, uint32_t solver, size_t steps) {
  DmpcDims d;
  CHECK(dmpc_plant_dims(model, &d));
  DmpcMpcOptions o;
  CHECK(dmpc_mpc_options_default(&o));
  o.horizon = 1; /* one stage = two flapping periods with the gait held */
  o.solver = solver;
  o.max_iterations = steps;
  o.learning_rate = 2e-2;
  o.tolerance = 0.0;
  DmpcMpc *mpc = NULL;
  CHECK(dmpc_mpc_create(model, &o, EFFICIENCY, &mpc));
  if (solver != DMPC_MPC_PROJECTED_QUASI_NEWTON) {
    double rates[MAX_NU];
    gait_rates(d.nu, rates);
    CHECK(dmpc_mpc_set_learning_rates(mpc, rates, d.nu));
  }
  return mpc;
}

static void write_csv(const char *path, const Run *r) {
  FILE *f = fopen(path, "w");
  if (f == NULL) {
    perror(path);
    exit(EXIT_FAILURE);
  }
  fprintf(f, "cycle,E,P_thrust,P_osc,eta_hat,eta_used,residual_thrust,residual_osc,estimated,time_cycle_s\n");
  for (int t = 0; t < r->n; t++)
    fprintf(f, "%d,%.10e,%.10e,%.10e,%.10e,%.10e,%.6e,%.6e,%d,%.3f\n", t, r->e[t], r->p_thrust[t], r->p_osc[t],
            r->eta_hat[t], r->eta_used[t], r->residual[t][0], r->residual[t][1], r->estimated[t], r->seconds[t]);
  fclose(f);
}

int main(int argc, char **argv) {
  const char *plant_name = "swimmer-small", *variant = "paper-adam", *out = ".";
  int grid = 0, cycles = 10, gait_steps = 5, estimate_every = 5, window = 5, offline = 0, check = 0, quiet = 0;
  double dt = 2e-3, eta_rate = 2.0, offline_e = NAN;
  for (int i = 1; i < argc; i++) {
    const char *a = argv[i];
    int more = i + 1 < argc;
    if (strcmp(a, "--plant") == 0 && more) plant_name = argv[++i];
    else if (strcmp(a, "--grid") == 0 && more) grid = atoi(argv[++i]);
    else if (strcmp(a, "--dt") == 0 && more) dt = atof(argv[++i]);
    else if (strcmp(a, "--cycles") == 0 && more) cycles = atoi(argv[++i]);
    else if (strcmp(a, "--variant") == 0 && more) variant = argv[++i];
    else if (strcmp(a, "--gait-steps") == 0 && more) gait_steps = atoi(argv[++i]);
    else if (strcmp(a, "--eta-rate") == 0 && more) eta_rate = atof(argv[++i]);
    else if (strcmp(a, "--estimate-every") == 0 && more) estimate_every = atoi(argv[++i]);
    else if (strcmp(a, "--window") == 0 && more) window = atoi(argv[++i]);
    else if (strcmp(a, "--offline") == 0 && more) offline = atoi(argv[++i]);
    else if (strcmp(a, "--out") == 0 && more) out = argv[++i];
    else if (strcmp(a, "--check") == 0) check = 1;
    else if (strcmp(a, "--quiet") == 0) quiet = 1;
    else {
      fprintf(stderr,
              "usage: %s [--plant NAME | --grid N [--dt DT]] [--cycles N] [--variant paper-adam|paper-backtracking|diffmpc]\n"
              "          [--gait-steps S] [--eta-rate R] [--estimate-every M] [--window W] [--offline K]\n"
              "          [--out DIR] [--check] [--quiet]\n",
              argv[0]);
      return 2;
    }
  }
  static Run run;
  char path[1024];
  if (cycles < 1 || cycles > MAX_CYCLES || gait_steps < 1 || window < 1 || estimate_every < 1) {
    fprintf(stderr, "--cycles must be in 1..%d; --gait-steps, --window, --estimate-every >= 1\n", MAX_CYCLES);
    return 2;
  }
  uint32_t mpc_solver, estimator_solver;
  if (strcmp(variant, "paper-adam") == 0) mpc_solver = DMPC_MPC_PROJECTED_ADAM, estimator_solver = DMPC_ESTIMATOR_GRADIENT_DESCENT;
  else if (strcmp(variant, "paper-backtracking") == 0) mpc_solver = DMPC_MPC_ADAM_BACKTRACKING, estimator_solver = DMPC_ESTIMATOR_GRADIENT_DESCENT;
  else if (strcmp(variant, "diffmpc") == 0) mpc_solver = DMPC_MPC_PROJECTED_QUASI_NEWTON, estimator_solver = DMPC_ESTIMATOR_LEVENBERG_MARQUARDT;
  else {
    fprintf(stderr, "unknown variant \"%s\" (paper-adam, paper-backtracking, diffmpc)\n", variant);
    return 2;
  }

  DmpcPlant *truth = NULL;
  if (grid > 0) {
    static char config[4096];
    grid_config(grid, dt, config, sizeof config);
    CHECK(dmpc_plant_create(config, &truth));
  } else {
    CHECK(dmpc_plant_create_default(plant_name, &truth));
  }
  DmpcDims d;
  CHECK(dmpc_plant_dims(truth, &d));
  if (d.ny != NY || d.ntheta != 1 || d.nu > MAX_NU || d.nx == 0) {
    fprintf(stderr, "not a swimmer with theta = [log eta]: nx %zu nu %zu ny %zu ntheta %zu\n", d.nx, d.nu, d.ny, d.ntheta);
    return EXIT_FAILURE;
  }
  static Progress truth_progress = {"warm-up", -1, 0, 0}, model_progress = {"model (MPC / estimator)", -1, 0, 0};
  truth_progress.quiet = model_progress.quiet = quiet;
  CHECK(dmpc_plant_set_progress(truth, on_progress, &truth_progress));
  double *x = malloc(d.nx * sizeof *x);
  if (x == NULL) abort();
  double t0 = now_s();
  CHECK(dmpc_plant_get_state(truth, x, d.nx)); /* the warm-up runs here */
  truth_progress.what = "true plant";
  printf("# swimmer %s: nx = %zu, nu = %zu, variant %s; warm-up %.1f s\n", grid > 0 ? "(grid)" : plant_name, d.nx, d.nu,
         variant, now_s() - t0);

  /* The model: a copy of the true plant whose theta we choose; MPC and estimator copy it. */
  DmpcPlant *model = NULL;
  CHECK(dmpc_plant_clone(truth, &model));
  CHECK(dmpc_plant_set_progress(model, on_progress, &model_progress));
  DmpcMpc *mpc = make_mpc(model, mpc_solver, (size_t)gait_steps);
  static char phase[3][96];
  static MpcProgress mpc_progress;
  mpc_progress = (MpcProgress){phase[0], sizeof phase[0], 0, cycles, gait_steps};
  CHECK(dmpc_mpc_set_progress(mpc, on_mpc_progress, &mpc_progress));
  DmpcEstimatorOptions eo;
  CHECK(dmpc_estimator_options_default(&eo));
  eo.window = (size_t)window;
  eo.capacity = (size_t)window;
  eo.solver = estimator_solver;
  eo.max_iterations = 1; /* one step per update, as the paper */
  eo.learning_rate = eta_rate;
  eo.tolerance = 0.0;
  DmpcEstimator *estimator = NULL;
  CHECK(dmpc_estimator_create(model, &eo, &estimator));

  double u[MAX_NU], u_next[MAX_NU], y[NY], y_pred[NY];
  double theta_true = log(ETA_TRUE), theta_hat = log(2 * ETA_TRUE);
  CHECK(dmpc_plant_nominal_input(truth, u, d.nu));

  if (offline > 0) {
    DmpcMpc *reference = make_mpc(model, DMPC_MPC_PROJECTED_ADAM, (size_t)offline);
    double start = now_s();
    CHECK(dmpc_mpc_solve(reference, x, d.nx, &theta_true, 1, u, d.nu, u_next, d.nu, NULL));
    static double history[4096];
    size_t len = 0;
    CHECK(dmpc_mpc_loss_history(reference, history, 4096, &len));
    offline_e = -INFINITY;
    for (size_t k = 0; k < len && k < 4096; k++) offline_e = fmax(offline_e, -history[k]);
    printf("# offline reference: %d gradient steps with eta known from the warmed-up state: E %.5f -> %.5f (%.1f s)\n",
           offline, len > 0 ? -history[0] : NAN, offline_e, now_s() - start);
    dmpc_mpc_free(reference);
    snprintf(path, sizeof path, "%s/swimmer_%s_offline.csv", out, variant);
    FILE *f = fopen(path, "w");
    if (f == NULL) {
      perror(path);
      exit(EXIT_FAILURE);
    }
    fprintf(f, "offline_E,gradient_steps\n%.10e,%d\n", offline_e, offline);
    fclose(f);
  }

  printf("%5s %10s %12s %12s %13s %11s %8s\n", "cycle", "E", "P_thrust", "P_osc", "eta-hat", "|dP|/P_osc", "s");
  for (int t = 0; t < cycles; t++) {
    double start = now_s();
    double theta_used = theta_hat;
    mpc_progress.cycle = t + 1;
    snprintf(phase[0], sizeof phase[0], "cycle %d/%d: MPC iteration 1/%d", t + 1, cycles, gait_steps);
    snprintf(phase[1], sizeof phase[1], "cycle %d/%d: true plant and prediction", t + 1, cycles);
    snprintf(phase[2], sizeof phase[2], "cycle %d/%d: estimator, %d records", t + 1, cycles, window);
    begin_phase(&model_progress, phase[0]);
    DmpcSolveInfo info = {.struct_size = sizeof info};
    CHECK(dmpc_mpc_solve(mpc, x, d.nx, &theta_hat, 1, u, d.nu, u_next, d.nu, &info));
    begin_phase(&truth_progress, phase[1]);
    begin_phase(&model_progress, phase[1]);
    CHECK(dmpc_plant_step(truth, u_next, d.nu, &theta_true, 1, y, NY));
    CHECK(dmpc_estimator_push(estimator, x, d.nx, u_next, d.nu, y, NY));
    /* The model's one-cycle-ahead prediction at the eta-hat the MPC planned with. */
    CHECK(dmpc_rollout(model, x, d.nx, u_next, d.nu, &theta_used, 1, y_pred, NY, NULL, 0));
    run.estimated[t] = (t + 1) % estimate_every == 0;
    if (run.estimated[t]) {
      begin_phase(&model_progress, phase[2]);
      DmpcSolveInfo est = {.struct_size = sizeof est};
      CHECK(dmpc_estimate_theta(estimator, &theta_hat, 1, &est));
    }
    CHECK(dmpc_plant_get_state(truth, x, d.nx));
    memcpy(u, u_next, d.nu * sizeof *u);
    run.e[t] = y[0] / y[1];
    run.p_thrust[t] = y[0];
    run.p_osc[t] = y[1];
    run.eta_hat[t] = exp(theta_hat);
    run.eta_used[t] = exp(theta_used);
    for (int o = 0; o < NY; o++) run.residual[t][o] = fabs(y_pred[o] - y[o]) / fabs(y[1]);
    run.seconds[t] = now_s() - start;
    run.n = t + 1;
    if (!quiet) fprintf(stderr, "\r%40s\r", ""); /* clear the progress line */
    printf("%5d %10.5f %12.5e %12.5e %13.6e %11.3e %8.1f%s\n", t, run.e[t], y[0], y[1], run.eta_hat[t],
           fmax(run.residual[t][0], run.residual[t][1]), run.seconds[t], run.estimated[t] ? "  (eta-hat updated)" : "");
    fflush(stdout);
    snprintf(path, sizeof path, "%s/swimmer_%s.csv", out, variant);
    write_csv(path, &run); /* after every cycle, so a long run can be watched and interrupted */
  }
  printf("# total %.1f s; CSV in %s (figure: python -m diffmpc.plots %s)\n", now_s() - t0, out, out);

  dmpc_estimator_free(estimator);
  dmpc_mpc_free(mpc);
  dmpc_plant_free(model);
  dmpc_plant_free(truth);
  free(x);
  if (check) {
    int last = run.n - 1;
    double err = fabs(run.eta_hat[last] / ETA_TRUE - 1), res = fmax(run.residual[last][0], run.residual[last][1]);
    if (!(err < 0.01 && res < 1e-3)) {
      fprintf(stderr, "check: eta-hat %.4e is %.2e from eta_true, last residual %.2e\n", run.eta_hat[last], err, res);
      return EXIT_FAILURE;
    }
    printf("check: eta-hat within 1%% of eta_true (%.2e), residual %.2e < 1e-3\n", err, res);
  }
  return EXIT_SUCCESS;
}
