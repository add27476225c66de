/* A minimal line-chart writer for the examples' figures: panels stacked vertically, each with
 * axes, ticks, labelled series, and optional horizontal reference lines. SVG, so no plotting
 * library is needed and the figures open in any browser. */
#ifndef DIFFMPC_SVG_PLOT_H
#define DIFFMPC_SVG_PLOT_H

#include <math.h>
#include <stdio.h>

#define SVG_MAX_SERIES 16
#define SVG_MAX_LINES 4

typedef struct {
  const char *label;
  const double *x;
  const double *y;
  size_t n;
  int dashed;
} SvgSeries;

typedef struct {
  const char *label;
  double y;
} SvgLine;

typedef struct {
  const char *title;
  const char *xlabel;
  const char *ylabel;
  int log_y;
  SvgSeries series[SVG_MAX_SERIES];
  size_t nseries;
  SvgLine lines[SVG_MAX_LINES];
  size_t nlines;
} SvgPanel;

static const char *svg_colour(size_t i) {
  static const char *palette[] = {"#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                                  "#e377c2", "#7f7f7f", "#bcbd22", "#17becf"};
  return palette[i % 10];
}

static double svg_map(double v, int log_scale) { return log_scale ? log10(v) : v; }

/* Writes the panels into `path`; returns 0 on success. */
static int svg_write(const char *path, const SvgPanel *panels, size_t npanels) {
  const double width = 820, panel_h = 330, left = 80, right = 200, top = 40, bottom = 50;
  FILE *f = fopen(path, "w");
  if (f == NULL) return -1;
  fprintf(f, "<svg xmlns='http://www.w3.org/2000/svg' width='%g' height='%g' font-family='sans-serif' "
             "font-size='12'>\n<rect width='100%%' height='100%%' fill='white'/>\n",
          width, panel_h * npanels);
  for (size_t p = 0; p < npanels; p++) {
    const SvgPanel *panel = &panels[p];
    double y0 = p * panel_h;
    double xmin = INFINITY, xmax = -INFINITY, ymin = INFINITY, ymax = -INFINITY;
    for (size_t s = 0; s < panel->nseries; s++) {
      for (size_t i = 0; i < panel->series[s].n; i++) {
        double x = panel->series[s].x[i], y = panel->series[s].y[i];
        if (!isfinite(x) || !isfinite(y) || (panel->log_y && y <= 0)) continue;
        y = svg_map(y, panel->log_y);
        xmin = fmin(xmin, x), xmax = fmax(xmax, x), ymin = fmin(ymin, y), ymax = fmax(ymax, y);
      }
    }
    for (size_t l = 0; l < panel->nlines; l++) {
      double y = svg_map(panel->lines[l].y, panel->log_y);
      ymin = fmin(ymin, y), ymax = fmax(ymax, y);
    }
    if (!(xmax > xmin)) xmax = xmin + 1;
    if (!(ymax > ymin)) ymax = ymin + 1;
    double pad = 0.05 * (ymax - ymin);
    ymin -= pad, ymax += pad;
    double pw = width - left - right, ph = panel_h - top - bottom;
#define SX(v) (left + ((v) - xmin) / (xmax - xmin) * pw)
#define SY(v) (y0 + top + (1 - (svg_map((v), panel->log_y) - ymin) / (ymax - ymin)) * ph)
    fprintf(f, "<text x='%g' y='%g' font-size='14' font-weight='bold'>%s</text>\n", left, y0 + 24,
            panel->title);
    fprintf(f, "<rect x='%g' y='%g' width='%g' height='%g' fill='none' stroke='black'/>\n", left,
            y0 + top, pw, ph);
    for (int t = 0; t <= 5; t++) {
      double xv = xmin + t * (xmax - xmin) / 5, yv = ymin + t * (ymax - ymin) / 5;
      double label = panel->log_y ? pow(10, yv) : yv;
      /* Whole numbers on a step or iteration axis. */
      if (xmax - xmin >= 5) xv = round(xv);
      fprintf(f, "<text x='%g' y='%g' text-anchor='middle'>%.3g</text>\n", SX(xv),
              y0 + top + ph + 16, xv);
      fprintf(f, "<text x='%g' y='%g' text-anchor='end'>%.3g</text>\n", left - 6,
              y0 + top + (1 - (yv - ymin) / (ymax - ymin)) * ph + 4, label);
    }
    fprintf(f, "<text x='%g' y='%g' text-anchor='middle'>%s</text>\n", left + pw / 2,
            y0 + panel_h - 10, panel->xlabel);
    fprintf(f, "<text transform='translate(18,%g) rotate(-90)' text-anchor='middle'>%s</text>\n",
            y0 + top + ph / 2, panel->ylabel);
    for (size_t l = 0; l < panel->nlines; l++) {
      double y = SY(panel->lines[l].y);
      fprintf(f, "<line x1='%g' y1='%g' x2='%g' y2='%g' stroke='black' stroke-dasharray='6,4'/>\n",
              left, y, left + pw, y);
      fprintf(f, "<text x='%g' y='%g' font-style='italic'>%s</text>\n", left + 6, y - 4,
              panel->lines[l].label);
    }
    for (size_t s = 0; s < panel->nseries; s++) {
      const SvgSeries *series = &panel->series[s];
      fprintf(f, "<polyline fill='none' stroke='%s' stroke-width='1.8'%s points='", svg_colour(s),
              series->dashed ? " stroke-dasharray='4,3'" : "");
      for (size_t i = 0; i < series->n; i++) {
        if (!isfinite(series->y[i]) || (panel->log_y && series->y[i] <= 0)) continue;
        fprintf(f, "%.2f,%.2f ", SX(series->x[i]), SY(series->y[i]));
      }
      fprintf(f, "'/>\n");
      double ly = y0 + top + 14 + 16.0 * s;
      fprintf(f, "<line x1='%g' y1='%g' x2='%g' y2='%g' stroke='%s' stroke-width='2'/>\n",
              left + pw + 30, ly + 40, left + pw + 50, ly + 40, svg_colour(s));
      fprintf(f, "<text x='%g' y='%g'>%s</text>\n", left + pw + 55, ly + 44, series->label);
    }
#undef SX
#undef SY
  }
  fprintf(f, "</svg>\n");
  return fclose(f) == 0 ? 0 : -1;
}

#endif
