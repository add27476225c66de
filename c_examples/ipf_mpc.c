/* The paper's accelerator experiment (Sec. VI) through the C ABI: 11 closed-loop steps of
 * static-horizon MPC on the IPF beamline with expanding-window estimation of the incoming beam
 * (theta = sigma_x, sigma_px, sigma_y, sigma_py), exactly as data/ipf/experiment.json says; then
 * the same loop with diffmpc's own solvers (SQP/quasi-Newton MPC, Levenberg-Marquardt), side by side.
 *
 * Each step t: measure the true plant's 8 beam sizes at the applied setpoints u_t, add the record,
 * re-estimate theta over all records so far, and solve the MPC from u_t for u_{t+1}.
 *
 * Usage: ipf_mpc [--out DIR] [--steps N] [--check] [--quiet]
 *   --out DIR   write ipf_<variant>.csv (one row per step) and ipf_<variant>_loss_history.csv
 *               (the loss at every solver iteration) into DIR (default: .); the figures are drawn
 *               from them by `python -m diffmpc.plots DIR`
 *   --check     exit non-zero unless the paper's result holds (used by CTest)
 */
#define _POSIX_C_SOURCE 200809L /* clock_gettime */
#include <math.h>
#include <string.h>
#include <time.h>

#include "common.h"

#define MAX_STEPS 64
#define NU 7
#define NY 8
#define NTHETA 4
#define HORIZON 5
/* Losses kept per solve. The hard-constrained variant's augmented Lagrangian runs several inner
 * solves, so its history (e.g. 384 entries) is longer than max_iterations; what does not fit is
 * counted, not read (the library reports the full length and copies at most the buffer's). */
#define MAX_HISTORY 2048

/* experiment.json */
static const double THETA_TRUE[NTHETA] = {0.005, 0.001, 0.0045, 0.0009};
static const double THETA_GUESS[NTHETA] = {0.0065, 0.0007, 0.003375, 0.00126};
static const double THETA_MIN[NTHETA] = {1e-4, 1e-5, 1e-4, 1e-5};
static const double THETA_MAX[NTHETA] = {0.05, 0.01, 0.05, 0.01};
static const double U_MIN = -4.0, U_MAX = 4.0, DU_MAX = 0.1;
static const double LIMIT_MM = 14.0, TARGET_MM = 10.0;
/* Losses in mm (output_scale 1e3): the paper's eq. (20)-(22) with lambda_smooth = 1e-4. */
static const char *OBJECTIVE =
    "{\"output_scale\": 1000.0, \"terms\": ["
    "{\"type\": \"track\", \"outputs\": [6, 7], \"reference\": [0.01, 0.01], \"weight\": 1.0},"
    "{\"type\": \"smooth\", \"weight\": 1e-4},"
    "{\"type\": \"soft_upper\", \"outputs\": \"all\", \"bound\": 0.014, \"weight\": 1.0}]}";

/* diffmpc's variant enforces the 14 mm limit as a hard constraint (augmented Lagrangian) with a
 * 0.1 mm margin, instead of the paper's soft hinge that the exact optimiser is free to trade
 * against tracking, and weights the end of the horizon as well as every stage: with the stage
 * costs alone the plan spends its first stages on the constraint and sigma_D dips to 3 mm
 * (sigma_x, step 2) before it settles; the terminal weight lands sigma_D on 10 mm at the first
 * step and keeps it there (the quality table below; examples/ipf_closed_loop.rs). */
static const char *OBJECTIVE_HARD =
    "{\"output_scale\": 1000.0, \"terms\": ["
    "{\"type\": \"track\", \"outputs\": [6, 7], \"reference\": [0.01, 0.01], \"weight\": 1.0},"
    "{\"type\": \"terminal\", \"outputs\": [6, 7], \"reference\": [0.01, 0.01], \"weight\": 4.0},"
    "{\"type\": \"smooth\", \"weight\": 1e-4},"
    "{\"type\": \"hard_upper\", \"outputs\": \"all\", \"bound\": 0.0139}]}";

typedef struct {
  const char *name;
  const char *objective;
  uint32_t mpc_solver;
  size_t mpc_iterations;
  double mpc_learning_rate;
  uint32_t estimator_solver;
  size_t estimator_iterations;
  double estimator_learning_rate;
} Variant;

static const Variant VARIANTS[2] = {
    {"paper", "soft 14 mm hinge", DMPC_MPC_PROJECTED_ADAM, 50, 1e-2, DMPC_ESTIMATOR_ADAM, 50, 1e-3},
    {"diffmpc", "hard 13.9 mm limit, terminal weight", DMPC_MPC_PROJECTED_QUASI_NEWTON, 100, 1e-2, DMPC_ESTIMATOR_LEVENBERG_MARQUARDT, 20, 1e-3},
};

typedef struct {
  double u[MAX_STEPS][NU];
  double y_mm[MAX_STEPS][NY];
  double theta[MAX_STEPS][NTHETA];
  double theta_error[MAX_STEPS]; /* max relative error of theta-hat after the step's update */
  double mpc_loss[MAX_STEPS];
  double estimation_loss[MAX_STEPS];
  double time_ms[MAX_STEPS];
  double mpc_history[MAX_STEPS][MAX_HISTORY];
  size_t mpc_history_len[MAX_STEPS]; /* entries stored: min(full length, MAX_HISTORY) */
  double estimation_history[MAX_STEPS][MAX_HISTORY];
  size_t estimation_history_len[MAX_STEPS];
  size_t truncated; /* history entries that did not fit, over the whole run */
} Run;

/* Stores a loss history the library reported as `written` long into a buffer of MAX_HISTORY:
 * only the stored part may be read back. */
static size_t stored_length(size_t written, Run *run) {
  if (written <= MAX_HISTORY) return written;
  run->truncated += written - MAX_HISTORY;
  return MAX_HISTORY;
}

static double now_ms(void) {
  struct timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return ts.tv_sec * 1e3 + ts.tv_nsec * 1e-6;
}

static void run_loop(const Variant *v, int steps, Run *run) {
  DmpcPlant *truth = NULL, *model = NULL;
  CHECK(dmpc_plant_create_default("ipf", &truth));
  CHECK(dmpc_plant_create_default("ipf", &model));
  DmpcDims dims;
  CHECK(dmpc_plant_dims(model, &dims));
  if (dims.nu != NU || dims.ny != NY || dims.ntheta != NTHETA || dims.nx != 0) {
    fprintf(stderr, "unexpected ipf dimensions\n");
    exit(EXIT_FAILURE);
  }

  DmpcMpcOptions mpc_options;
  CHECK(dmpc_mpc_options_default(&mpc_options));
  mpc_options.horizon = HORIZON;
  mpc_options.solver = v->mpc_solver;
  mpc_options.max_iterations = v->mpc_iterations;
  mpc_options.learning_rate = v->mpc_learning_rate;
  DmpcMpc *mpc = NULL;
  CHECK(dmpc_mpc_create(model, &mpc_options, v->mpc_solver == DMPC_MPC_PROJECTED_ADAM ? OBJECTIVE : OBJECTIVE_HARD, &mpc));
  double u_min[NU], u_max[NU], du_max[NU];
  for (int j = 0; j < NU; j++) u_min[j] = U_MIN, u_max[j] = U_MAX, du_max[j] = DU_MAX;
  CHECK(dmpc_mpc_set_bounds(mpc, u_min, u_max, NU, du_max, NU));

  DmpcEstimatorOptions est_options;
  CHECK(dmpc_estimator_options_default(&est_options));
  est_options.window = 0; /* expanding: all records so far */
  est_options.solver = v->estimator_solver;
  est_options.max_iterations = v->estimator_iterations;
  est_options.learning_rate = v->estimator_learning_rate;
  est_options.output_scale = 1000.0;
  DmpcEstimator *estimator = NULL;
  CHECK(dmpc_estimator_create(model, &est_options, &estimator));
  CHECK(dmpc_estimator_set_bounds(estimator, THETA_MIN, THETA_MAX, NTHETA));
  /* The paper's Adam works on theta / theta_guess. */
  uint32_t kinds[NTHETA] = {DMPC_REPARAM_SCALE, DMPC_REPARAM_SCALE, DMPC_REPARAM_SCALE, DMPC_REPARAM_SCALE};
  CHECK(dmpc_estimator_set_reparameterization(estimator, kinds, NTHETA, THETA_GUESS, NTHETA));

  double u[NU], theta_hat[NTHETA], y[NY];
  CHECK(dmpc_plant_nominal_input(truth, u, NU)); /* u_initial = the lattice's settings */
  memcpy(theta_hat, THETA_GUESS, sizeof theta_hat);
  for (int t = 0; t < steps; t++) {
    double start = now_ms();
    CHECK(dmpc_plant_step(truth, u, NU, THETA_TRUE, NTHETA, y, NY));
    CHECK(dmpc_estimator_push(estimator, NULL, 0, u, NU, y, NY));
    DmpcSolveInfo est_info = {.struct_size = sizeof est_info};
    CHECK(dmpc_estimate_theta(estimator, theta_hat, NTHETA, &est_info));
    size_t written = 0;
    CHECK(dmpc_estimator_loss_history(estimator, run->estimation_history[t], MAX_HISTORY, &written));
    run->estimation_history_len[t] = stored_length(written, run);
    DmpcSolveInfo mpc_info = {.struct_size = sizeof mpc_info};
    double u_next[NU];
    CHECK(dmpc_mpc_solve(mpc, NULL, 0, theta_hat, NTHETA, u, NU, u_next, NU, &mpc_info));
    CHECK(dmpc_mpc_loss_history(mpc, run->mpc_history[t], MAX_HISTORY, &written));
    run->mpc_history_len[t] = stored_length(written, run);
    run->time_ms[t] = now_ms() - start;

    memcpy(run->u[t], u, sizeof u);
    for (int i = 0; i < NY; i++) run->y_mm[t][i] = 1e3 * y[i];
    memcpy(run->theta[t], theta_hat, sizeof theta_hat);
    double err = 0;
    for (int i = 0; i < NTHETA; i++) err = fmax(err, fabs(theta_hat[i] / THETA_TRUE[i] - 1));
    run->theta_error[t] = err;
    run->mpc_loss[t] = mpc_info.final_loss;
    run->estimation_loss[t] = est_info.final_loss;
    memcpy(u, u_next, sizeof u);
  }
  dmpc_estimator_free(estimator);
  dmpc_mpc_free(mpc);
  dmpc_plant_free(model);
  dmpc_plant_free(truth);
}

static void print_run(const Variant *v, const Run *r, int steps) {
  printf("\n== %s solvers (%s) ==\n", v->name, v->objective);
  printf("%4s |%s| %-55s | %9s | %10s %10s | %7s\n", "step",
         "  sx_a  sy_a  sx_b  sy_b  sx_c  sy_c  sx_d  sy_d [mm] ", "Q1..Q7 [1/m^2]", "theta err",
         "MPC loss", "est. loss", "ms");
  for (int t = 0; t < steps; t++) {
    printf("%4d |", t);
    for (int i = 0; i < NY; i++) printf("%6.2f", r->y_mm[t][i]);
    printf(" | ");
    for (int j = 0; j < NU; j++) printf("%7.3f ", r->u[t][j]);
    printf("| %9.2e | %10.3e %10.3e | %7.3f\n", r->theta_error[t], r->mpc_loss[t],
           r->estimation_loss[t], r->time_ms[t]);
  }
}

static int first_feasible_step(const Run *r, int steps) {
  for (int t = 0; t < steps; t++) {
    int ok = 1;
    for (int s = t; s < steps && ok; s++)
      for (int i = 0; i < NY; i++) ok &= r->y_mm[s][i] < LIMIT_MM;
    if (ok) return t;
  }
  return -1;
}

static double terminal_error_mm(const Run *r, int steps) {
  return fmax(fabs(r->y_mm[steps - 1][6] - TARGET_MM), fabs(r->y_mm[steps - 1][7] - TARGET_MM));
}

/* How sigma_D = (sx_d, sy_d) travels to 10 mm (as `quality` in examples/ipf_closed_loop.rs). */
typedef struct {
  double integrated_mm;       /* sum over steps and both sizes of |sigma_D - 10 mm| */
  double worst_overshoot_mm;  /* largest move past 10 mm to the far side from the start; 0 if none */
  int settle_step;            /* first step from which both stay within 0.5 mm; -1: never */
  double max_from_step_2_mm;  /* largest of the 8 sizes from step 2 on */
} Quality;

static Quality quality(const Run *r, int steps) {
  Quality q = {0.0, 0.0, -1, 0.0};
  for (int o = 6; o <= 7; o++) {
    double side = r->y_mm[0][o] > TARGET_MM ? 1.0 : -1.0;
    for (int t = 0; t < steps; t++) {
      double error = r->y_mm[t][o] - TARGET_MM;
      q.integrated_mm += fabs(error);
      if (error * side < 0) q.worst_overshoot_mm = fmax(q.worst_overshoot_mm, fabs(error));
    }
  }
  for (int t = 0; t < steps && q.settle_step < 0; t++) {
    int ok = 1;
    for (int s = t; s < steps && ok; s++)
      ok &= fabs(r->y_mm[s][6] - TARGET_MM) <= 0.5 && fabs(r->y_mm[s][7] - TARGET_MM) <= 0.5;
    if (ok) q.settle_step = t;
  }
  for (int t = 2; t < steps; t++)
    for (int i = 0; i < NY; i++) q.max_from_step_2_mm = fmax(q.max_from_step_2_mm, r->y_mm[t][i]);
  return q;
}

static void write_csv(const char *dir, const Variant *v, const Run *r, int steps) {
  char path[1024];
  snprintf(path, sizeof path, "%s/ipf_%s.csv", dir, v->name);
  FILE *f = fopen(path, "w");
  if (f == NULL) {
    perror(path);
    exit(EXIT_FAILURE);
  }
  fprintf(f, "step");
  for (int j = 1; j <= NU; j++) fprintf(f, ",u_Q%d", j);
  const char *names[NY] = {"sx_a", "sy_a", "sx_b", "sy_b", "sx_c", "sy_c", "sx_d", "sy_d"};
  for (int i = 0; i < NY; i++) fprintf(f, ",%s_mm", names[i]);
  fprintf(f, ",sigma_x,sigma_px,sigma_y,sigma_py,theta_rel_error,mpc_loss,estimation_loss,time_ms\n");
  for (int t = 0; t < steps; t++) {
    fprintf(f, "%d", t);
    for (int j = 0; j < NU; j++) fprintf(f, ",%.17g", r->u[t][j]);
    for (int i = 0; i < NY; i++) fprintf(f, ",%.17g", r->y_mm[t][i]);
    for (int i = 0; i < NTHETA; i++) fprintf(f, ",%.17g", r->theta[t][i]);
    fprintf(f, ",%.6e,%.6e,%.6e,%.4f\n", r->theta_error[t], r->mpc_loss[t], r->estimation_loss[t],
            r->time_ms[t]);
  }
  fclose(f);
}

/* Long format, one row per solver iteration: problem (mpc | estimation), step, iteration, loss. */
static void write_history_csv(const char *dir, const Variant *v, const Run *r, int steps) {
  char path[1024];
  snprintf(path, sizeof path, "%s/ipf_%s_loss_history.csv", dir, v->name);
  FILE *f = fopen(path, "w");
  if (f == NULL) {
    perror(path);
    exit(EXIT_FAILURE);
  }
  fprintf(f, "problem,step,iteration,loss\n");
  for (int t = 0; t < steps; t++) {
    for (size_t k = 0; k < r->mpc_history_len[t]; k++) fprintf(f, "mpc,%d,%zu,%.17g\n", t, k, r->mpc_history[t][k]);
    for (size_t k = 0; k < r->estimation_history_len[t]; k++)
      fprintf(f, "estimation,%d,%zu,%.17g\n", t, k, r->estimation_history[t][k]);
  }
  fclose(f);
}

int main(int argc, char **argv) {
  const char *out = ".";
  int steps = 11, check = 0, quiet = 0;
  for (int i = 1; i < argc; i++) {
    if (strcmp(argv[i], "--out") == 0 && i + 1 < argc) out = argv[++i];
    else if (strcmp(argv[i], "--steps") == 0 && i + 1 < argc) steps = atoi(argv[++i]);
    else if (strcmp(argv[i], "--check") == 0) check = 1;
    else if (strcmp(argv[i], "--quiet") == 0) quiet = 1;
    else {
      fprintf(stderr, "usage: %s [--out DIR] [--steps N] [--check] [--quiet]\n", argv[0]);
      return 2;
    }
  }
  if (steps < 1 || steps > MAX_STEPS) {
    fprintf(stderr, "--steps must be in 1..%d\n", MAX_STEPS);
    return 2;
  }
  static Run runs[2];
  for (int k = 0; k < 2; k++) {
    run_loop(&VARIANTS[k], steps, &runs[k]);
    if (!quiet) print_run(&VARIANTS[k], &runs[k], steps);
    write_csv(out, &VARIANTS[k], &runs[k], steps);
    write_history_csv(out, &VARIANTS[k], &runs[k], steps);
    if (runs[k].truncated > 0)
      fprintf(stderr, "%s: %zu loss-history entries beyond %d per solve not kept\n", VARIANTS[k].name,
              runs[k].truncated, MAX_HISTORY);
  }
  printf("\n%-34s %12s %12s\n", "", "paper", "diffmpc");
  printf("%-34s %12d %12d\n", "first step with all sizes < 14 mm", first_feasible_step(&runs[0], steps),
         first_feasible_step(&runs[1], steps));
  printf("%-34s %12.3e %12.3e\n", "final max |sigma_d - 10 mm| [mm]", terminal_error_mm(&runs[0], steps),
         terminal_error_mm(&runs[1], steps));
  Quality q[2] = {quality(&runs[0], steps), quality(&runs[1], steps)};
  printf("%-34s %12.3f %12.3f\n", "integrated |sigma_d - 10 mm| [mm]", q[0].integrated_mm, q[1].integrated_mm);
  printf("%-34s %12.3f %12.3f\n", "worst overshoot [mm]", q[0].worst_overshoot_mm, q[1].worst_overshoot_mm);
  printf("%-34s %12d %12d\n", "settled (0.5 mm) from step", q[0].settle_step, q[1].settle_step);
  printf("%-34s %12.3f %12.3f\n", "max size from step 2 [mm]", q[0].max_from_step_2_mm, q[1].max_from_step_2_mm);
  printf("\n== sigma_D = (sx_d, sy_d) per step [mm] ==\n%4s | %15s | %15s\n", "step", "paper", "diffmpc");
  for (int t = 0; t < steps; t++)
    printf("%4d | %7.3f %7.3f | %7.3f %7.3f\n", t, runs[0].y_mm[t][6], runs[0].y_mm[t][7], runs[1].y_mm[t][6],
           runs[1].y_mm[t][7]);
  for (int t = 0; t < steps; t++) {
    char label[64];
    snprintf(label, sizeof label, "theta-hat rel. error after step %d", t);
    printf("%-34s %12.2e %12.2e\n", label, runs[0].theta_error[t], runs[1].theta_error[t]);
  }
  printf("\nCSV written to %s (figures: python -m diffmpc.plots %s)\n", out, out);
  if (check) {
    int ok = 1;
    int f0 = first_feasible_step(&runs[0], steps);
    /* The paper: all 8 sizes below 14 mm from step 3 on, terminal sizes within 0.5 mm of 10 mm. */
    if (f0 < 0 || f0 > 3) ok = 0, fprintf(stderr, "check: paper run feasible only from step %d\n", f0);
    if (steps >= 11 && terminal_error_mm(&runs[0], steps) > 0.5)
      ok = 0, fprintf(stderr, "check: paper run ends %.3f mm from target\n", terminal_error_mm(&runs[0], steps));
    if (runs[1].theta_error[0] > 0.01)
      ok = 0, fprintf(stderr, "check: diffmpc theta error after the first update %.3g\n", runs[1].theta_error[0]);
    /* Issue 11: diffmpc's trajectory at least as good as the paper's on every metric, and its
     * final result exact. */
    if (steps >= 11) {
      if (q[1].integrated_mm > q[0].integrated_mm || q[1].worst_overshoot_mm > q[0].worst_overshoot_mm ||
          q[1].settle_step < 0 || (q[0].settle_step >= 0 && q[1].settle_step > q[0].settle_step) ||
          q[1].max_from_step_2_mm >= LIMIT_MM)
        ok = 0, fprintf(stderr, "check: diffmpc trajectory worse than the paper's on some metric\n");
      if (terminal_error_mm(&runs[1], steps) > 1e-6)
        ok = 0, fprintf(stderr, "check: diffmpc run ends %.3g mm from target\n", terminal_error_mm(&runs[1], steps));
    }
    if (!ok) return EXIT_FAILURE;
    printf("check: the paper's result holds\n");
  }
  return EXIT_SUCCESS;
}
