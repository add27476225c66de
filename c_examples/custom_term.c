/* A custom objective term written from the header's description of DmpcCustomTermFn alone:
 * y and u hold the whole horizon (row-major horizon x ny_p and horizon x nu_p), and ny, nu are
 * those TOTAL lengths, so the plant's per-stage dimensions are ny / horizon and nu / horizon.
 * The term reimplements the built-in "track" term, (1/N) sum_k |y_k - r|^2, and the controller
 * using it must plan what the built-in term plans. */
#include <math.h>
#include <string.h>

#include "common.h"

static const char *PLANT =
    "{\"kind\": \"linear\", \"A\": [[1.0, 0.1], [-0.2, 0.9]], \"B\": [[0.0], [0.1]],"
    " \"C\": [[1.0, 0.0], [0.3, 1.0]], \"x0\": [1.0, -0.5], \"parameters\": [\"A.1.1\"]}";

typedef struct Expected {
  size_t ny_plant, nu_plant;
  int calls, bad_lengths;
} Expected;

static const double REFERENCE[2] = {0.2, -0.1};

static int track(const double *y, size_t ny, const double *u, size_t nu, size_t horizon,
                 double *y_bar, double *u_bar, double *loss, void *user_data) {
  Expected *expected = user_data;
  ++expected->calls;
  (void)u;
  (void)u_bar;
  /* The header: ny = horizon * ny_plant and nu = horizon * nu_plant. */
  if (horizon == 0 || ny != horizon * expected->ny_plant || nu != horizon * expected->nu_plant) {
    ++expected->bad_lengths;
    return 1;
  }
  size_t ny_p = ny / horizon;
  double total = 0.0;
  for (size_t k = 0; k < horizon; ++k) {
    for (size_t i = 0; i < ny_p; ++i) {
      double r = y[k * ny_p + i] - REFERENCE[i];
      total += r * r / (double)horizon;
      y_bar[k * ny_p + i] = 2.0 * r / (double)horizon;
    }
  }
  *loss = total;
  return 0;
}

int main(void) {
  DmpcPlant *p = NULL;
  CHECK(dmpc_plant_create(PLANT, &p));
  DmpcDims dims;
  CHECK(dmpc_plant_dims(p, &dims));
  DmpcMpcOptions options;
  CHECK(dmpc_mpc_options_default(&options));
  options.horizon = 6;

  DmpcMpc *builtin = NULL, *custom = NULL;
  CHECK(dmpc_mpc_create(p, &options,
                        "{\"terms\": [{\"type\": \"track\", \"outputs\": [0, 1],"
                        " \"reference\": [0.2, -0.1], \"weight\": 1.0},"
                        " {\"type\": \"smooth\", \"weight\": 1e-3}]}",
                        &builtin));
  Expected expected = {dims.ny, dims.nu, 0, 0};
  DmpcCustomTerm term = {track, &expected, 1.0};
  CHECK(dmpc_mpc_create_with_terms(p, &options, "{\"terms\": [{\"type\": \"smooth\", \"weight\": 1e-3}]}",
                                   &term, 1, &custom));

  double x_hat[2] = {0.4, -0.3}, theta[1] = {0.9}, u_prev[1] = {0.05};
  double ua[1], ub[1];
  CHECK(dmpc_mpc_solve(builtin, x_hat, 2, theta, 1, u_prev, 1, ua, 1, NULL));
  CHECK(dmpc_mpc_solve(custom, x_hat, 2, theta, 1, u_prev, 1, ub, 1, NULL));

  int failures = 0;
  if (expected.bad_lengths != 0 || expected.calls == 0) {
    fprintf(stderr, "FAIL the callback saw lengths other than the header's (%d of %d calls)\n",
            expected.bad_lengths, expected.calls);
    ++failures;
  }
  /* Same math, different summation order: equal to a few ulps of the O(0.1) inputs. */
  if (fabs(ua[0] - ub[0]) > 1e-12) {
    fprintf(stderr, "FAIL built-in plans %.17g, the callback %.17g\n", ua[0], ub[0]);
    ++failures;
  }
  dmpc_mpc_free(builtin);
  dmpc_mpc_free(custom);
  dmpc_plant_free(p);
  if (failures == 0) printf("custom_term: %d calls, u = %.6f as the built-in term\n", expected.calls, ub[0]);
  return failures == 0 ? EXIT_SUCCESS : EXIT_FAILURE;
}
