"""The paper's figures, drawn with matplotlib from the CSV files the C and Python examples write.

- IPF beamline (``ipf_<variant>.csv`` and ``ipf_<variant>_loss_history.csv``, from
  ``c_examples/ipf_mpc.c`` or ``python/examples/ipf_mpc.py``): quadrupole setpoints and beam
  sizes per closed-loop step with the 14 mm limit and the 10 mm target, and the MPC and
  estimation losses per iteration of the first steps on log axes; with both variants' CSVs in
  one directory, ``ipf_quality``: the two trajectories of sigma_D and of the largest size side
  by side.
- Swimmer (``swimmer_<variant>.csv``, from ``c_examples/swimmer_mpc.c``,
  ``python/examples/swimmer_mpc.py`` or the Rust example; an optional
  ``swimmer_<variant>_offline.csv`` holds the offline reference E): the paper's three panels,
  (a) swimming efficiency with its 5-point centred mean, (b) the viscosity estimate, (c) the
  power-prediction residual.
- Swimmer MHE (``<stem>_state.csv`` from ``examples/swimmer_mhe.rs``, with an optional
  ``<stem>_coupled.csv``): the relative L2 error of the estimated velocity field per cycle against
  the open-loop model's, E of the loop on the estimated state against the loop on the true state,
  and the coupled estimate of the viscosity.

Each figure is written as PNG and SVG. From the command line::

    python -m diffmpc.plots build/demo            # every example CSV in the directory
    python -m diffmpc.plots run/swimmer_diffmpc.csv --offline-e 0.0196 --out figures/
"""

from __future__ import annotations

import argparse
import csv
import pathlib
import re
import sys
from typing import Dict, Iterable, List, Optional, Sequence, Union

import numpy as np

PathLike = Union[str, pathlib.Path]

LIMIT_MM = 14.0
TARGET_MM = 10.0
ETA_TRUE = 1e-3
SCREENS = ("A", "B", "C", "D")
#: The beam-size columns of the IPF CSV: sigma_x and sigma_y at each screen.
SIZE_COLUMNS = [f"s{plane}_{screen.lower()}_mm" for screen in SCREENS for plane in "xy"]
FORMATS = ("png", "svg")


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")  # files only; no display needed
    import matplotlib.pyplot as plt
    plt.rcParams.update({
        "font.size": 9, "axes.titlesize": 10, "axes.labelsize": 9, "legend.fontsize": 8,
        "axes.grid": True, "grid.alpha": 0.3, "grid.linewidth": 0.6, "lines.linewidth": 1.4,
        "axes.spines.top": False, "axes.spines.right": False, "savefig.bbox": "tight",
        "svg.fonttype": "none",
    })
    return plt


def read_csv(path: PathLike) -> Dict[str, np.ndarray]:
    """A CSV with a header row as columns of floats (a column that is not numeric is kept as
    strings)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ValueError(f"{path}: no rows")
    columns: Dict[str, np.ndarray] = {}
    for key in rows[0]:
        values = [row[key] for row in rows]
        try:
            columns[key] = np.array([float(v) for v in values])
        except ValueError:
            columns[key] = np.array(values)
    return columns


def _floats(column: np.ndarray) -> np.ndarray:
    """A column with empty cells (kept as strings by ``read_csv``) as floats, NaN where empty."""
    return np.array([float(v) if v != "" else np.nan for v in column])


def _save(fig, stem: pathlib.Path, formats: Sequence[str]) -> List[pathlib.Path]:
    paths = []
    for fmt in formats:
        path = stem.with_name(f"{stem.name}.{fmt}")
        fig.savefig(path, dpi=200)
        paths.append(path)
    return paths


def _variant_title(stem: str, prefix: str) -> str:
    variant = stem[len(prefix):] if stem.startswith(prefix) else stem
    return variant.replace("_", " ")


def ipf_figures(csv_path: PathLike, history_path: Optional[PathLike] = None,
                out_dir: Optional[PathLike] = None,
                formats: Sequence[str] = FORMATS) -> List[pathlib.Path]:
    """The IPF closed loop: ``<stem>_setpoints_sizes`` and (with the loss history)
    ``<stem>_losses``, where ``<stem>`` is the CSV's name without ``.csv``."""
    plt = _pyplot()
    csv_path = pathlib.Path(csv_path)
    out = pathlib.Path(out_dir) if out_dir is not None else csv_path.parent
    out.mkdir(parents=True, exist_ok=True)
    if history_path is None:
        candidate = csv_path.with_name(csv_path.stem + "_loss_history.csv")
        history_path = candidate if candidate.exists() else None
    data = read_csv(csv_path)
    steps = data["step"]
    variant = _variant_title(csv_path.stem, "ipf_")
    written: List[pathlib.Path] = []

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 5.6), sharex=True,
                                      gridspec_kw={"hspace": 0.12})
    colors = plt.get_cmap("tab10").colors
    for j in range(7):
        top.plot(steps, data[f"u_Q{j + 1}"], marker="o", markersize=3, color=colors[j],
                 label=f"Q{j + 1}")
    top.set_ylabel(r"quadrupole strength $k_1$ [m$^{-2}$]")
    top.set_title(f"IPF closed loop, {variant} solvers")
    top.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    for s, screen in enumerate(SCREENS):
        for plane, style in (("x", "-"), ("y", ":")):
            bottom.plot(steps, data[f"s{plane}_{screen.lower()}_mm"], style, marker="o",
                        markersize=3, color=colors[s],
                        label=rf"$\sigma_{plane}$ at {screen}")
    bottom.axhline(LIMIT_MM, color="black", linestyle="--", linewidth=1.2,
                   label=f"{LIMIT_MM:g} mm limit")
    bottom.axhline(TARGET_MM, color="0.45", linestyle="-.", linewidth=1.2,
                   label=f"{TARGET_MM:g} mm target (D)")
    bottom.set_xlabel("closed-loop step")
    bottom.set_ylabel("rms beam size [mm]")
    bottom.set_xticks(steps)
    bottom.legend(ncol=2, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    written += _save(fig, out / f"{csv_path.stem}_setpoints_sizes", formats)
    plt.close(fig)

    if history_path is not None:
        history = read_csv(history_path)
        fig, axes = plt.subplots(1, 2, figsize=(7.2, 3.0), gridspec_kw={"wspace": 0.3})
        for ax, problem, label in ((axes[0], "mpc", "MPC objective $J$"),
                                   (axes[1], "estimation", "estimation loss")):
            chosen = history["problem"] == problem
            for step in np.unique(history["step"][chosen])[:5]:
                rows = chosen & (history["step"] == step)
                loss = history["loss"][rows]
                ax.plot(history["iteration"][rows][loss > 0], loss[loss > 0],
                        label=f"step {int(step)}")
            ax.set_yscale("log")
            ax.set_xlabel("iteration")
            ax.set_ylabel(label)
            ax.set_title(f"{label}, first steps ({variant})")
        # The same steps in both panels: one legend, beside them, clear of the curves.
        axes[1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
        written += _save(fig, out / f"{csv_path.stem}_losses", formats)
        plt.close(fig)
    return written


def ipf_quality_figure(csv_paths: Dict[str, PathLike], out_stem: PathLike,
                       formats: Sequence[str] = FORMATS) -> List[pathlib.Path]:
    """The IPF closed loop of several variants side by side (``{title: ipf_<variant>.csv}``): one
    column per variant, sigma_x and sigma_y at screen D against the 10 mm target (top) and the
    largest of the 8 sizes against the 14 mm limit (bottom), on shared axes."""
    plt = _pyplot()
    out_stem = pathlib.Path(out_stem)
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    runs = {name: read_csv(path) for name, path in csv_paths.items()}
    fig, axes = plt.subplots(2, len(runs), figsize=(3.4 * len(runs), 4.8), sharex=True,
                             sharey="row", squeeze=False,
                             gridspec_kw={"hspace": 0.12, "wspace": 0.08})
    colors = plt.get_cmap("tab10").colors
    for col, (name, data) in enumerate(runs.items()):
        top, bottom = axes[0, col], axes[1, col]
        steps = data["step"]
        for plane, color in (("x", colors[0]), ("y", colors[1])):
            top.plot(steps, data[f"s{plane}_d_mm"], marker="o", markersize=3, color=color,
                     label=rf"$\sigma_{plane}$ at D")
        top.axhspan(TARGET_MM - 0.5, TARGET_MM + 0.5, color="0.85", zorder=0,
                    label="10 mm ± 0.5 mm")
        top.axhline(TARGET_MM, color="0.45", linestyle="-.", linewidth=1.0)
        top.set_title(name)
        sizes = np.stack([data[c] for c in SIZE_COLUMNS], axis=1)
        bottom.plot(steps, sizes.max(axis=1), marker="o", markersize=3, color=colors[3],
                    label="largest of the 8 sizes")
        bottom.axhline(LIMIT_MM, color="black", linestyle="--", linewidth=1.2,
                       label=f"{LIMIT_MM:g} mm limit")
        bottom.set_xlabel("closed-loop step")
        bottom.set_xticks(steps)
    axes[0, 0].set_ylabel("rms size at screen D [mm]")
    axes[1, 0].set_ylabel("largest rms size [mm]")
    axes[0, -1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    axes[1, -1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    written = _save(fig, out_stem, formats)
    plt.close(fig)
    return written


def _centred_mean(values: np.ndarray, half_width: int = 2) -> np.ndarray:
    return np.array([values[max(0, i - half_width):i + half_width + 1].mean()
                     for i in range(len(values))])


def swimmer_figure(csv_path: PathLike, out_dir: Optional[PathLike] = None,
                   offline_e: Optional[float] = None,
                   formats: Sequence[str] = FORMATS) -> List[pathlib.Path]:
    """The swimmer loop's three panels as ``<stem>.png``/``.svg``. ``offline_e``: the offline
    reference efficiency (eta known); by default read from ``<stem>_offline.csv`` if present."""
    plt = _pyplot()
    csv_path = pathlib.Path(csv_path)
    out = pathlib.Path(out_dir) if out_dir is not None else csv_path.parent
    out.mkdir(parents=True, exist_ok=True)
    if offline_e is None:
        sidecar = csv_path.with_name(csv_path.stem + "_offline.csv")
        if sidecar.exists():
            offline_e = float(read_csv(sidecar)["offline_E"][0])
    data = read_csv(csv_path)
    cycle, efficiency = data["cycle"], data["E"]
    residual = np.maximum(data["residual_thrust"], data["residual_osc"])
    variant = _variant_title(csv_path.stem, "swimmer_")

    fig, (a, b, c) = plt.subplots(3, 1, figsize=(7.6, 7.2), sharex=True,
                                  gridspec_kw={"hspace": 0.28})
    a.plot(cycle, efficiency, "o", markersize=3.5, alpha=0.45, color="C0", label="E per cycle")
    a.plot(cycle, _centred_mean(efficiency), color="C0", label="5-cycle centred mean")
    if offline_e is not None:
        a.axhline(offline_e, color="black", linestyle="--", linewidth=1.2,
                  label=rf"offline optimum, $\eta$ known (E = {offline_e:.3g})")
    a.set_ylabel(r"$E = P_\mathrm{thrust} / P_\mathrm{osc}$")
    a.set_title(f"(a) swimming efficiency ({variant})", loc="left")
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "frameon": False}
    a.legend(**outside)

    b.plot(cycle, 1e3 * data["eta_hat"], marker="o", markersize=3, color="C1",
           label=r"$\hat\eta$")
    b.axhline(1e3 * ETA_TRUE, color="black", linestyle="--", linewidth=1.2,
              label=r"$\eta_\mathrm{true}$")
    b.set_ylabel(r"viscosity $\hat\eta$ [$10^{-3}$ m$^2$/s]")
    b.set_title("(b) viscosity estimate", loc="left")
    b.legend(**outside)

    positive = residual > 0
    c.plot(cycle[positive], residual[positive], marker="o", markersize=3, color="C2",
           label="model vs. measurement")
    c.axhline(1e-3, color="black", linestyle=":", linewidth=1.2, label=r"$10^{-3}$")
    c.set_yscale("log")
    c.set_ylabel(r"$\max |P_\mathrm{pred} - P_\mathrm{meas}| / P_\mathrm{osc}$")
    c.set_title("(c) power-prediction residual", loc="left")
    c.set_xlabel("MPC cycle")
    c.legend(**outside)
    if len(cycle) <= 12:
        c.set_xticks(cycle)
    written = _save(fig, out / csv_path.stem, formats)
    plt.close(fig)
    return written


def swimmer_mhe_figure(csv_path: PathLike, out_dir: Optional[PathLike] = None,
                       formats: Sequence[str] = FORMATS) -> List[pathlib.Path]:
    """The moving-horizon estimator's state error over time as ``<stem>.png``/``.svg`` from
    ``<stem>_state.csv`` (and, when present, the coupled run's ``<stem>_coupled.csv``): (a) the
    relative L2 error of the velocity field of the MHE estimate and of the open-loop model from the
    same prior, (b) E of the loop planning from the estimate and from the true state, (c) the
    coupled run's viscosity estimate, or the coupled loop's (the ``eta_hat`` column of
    ``<stem>_state.csv``, when its η̂ moved)."""
    plt = _pyplot()
    csv_path = pathlib.Path(csv_path)
    out = pathlib.Path(out_dir) if out_dir is not None else csv_path.parent
    out.mkdir(parents=True, exist_ok=True)
    stem = csv_path.stem[:-len("_state")] if csv_path.stem.endswith("_state") else csv_path.stem
    coupled_path = csv_path.with_name(stem + "_coupled.csv")
    data = read_csv(csv_path)
    coupled = read_csv(coupled_path) if coupled_path.exists() else None
    coupled_title = "(c) coupled (x, log η) estimate from the probes"
    if coupled is None and "eta_error" in data:
        # A coupled closed loop (``swimmer_mhe --run coupled-loop``) writes η̂ beside the state:
        # the η̂ after each cycle's MHE solve, the last row the final estimate.
        if np.nanmax(_floats(data["eta_error"])) > 0:
            coupled = {"cycle": data["cycle"], "eta_hat": _floats(data["eta_hat"])}
            coupled_title = "(c) η̂ of the coupled MHE the MPC plans with"
    panels = 3 if coupled is not None else 2
    fig, axes = plt.subplots(panels, 1, figsize=(7.6, 2.5 * panels), sharex=False,
                             gridspec_kw={"hspace": 0.45})
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "frameon": False}
    cycle = data["cycle"]
    a = axes[0]
    a.plot(cycle, data["error_open_loop"], marker="s", markersize=3, color="C7",
           label="open-loop model (no measurements)")
    a.plot(cycle, data["error_mhe"], marker="o", markersize=3.5, color="C0",
           label=r"MHE estimate $\hat x_t$")
    a.plot(cycle, data["error_mhe"][0] / 10 * np.ones_like(cycle), color="black",
           linestyle=":", linewidth=1.0, label="10× below the prior")
    a.set_yscale("log")
    a.set_ylabel(r"$\|\hat u - u\| / \|u - U_\infty\|$")
    a.set_xlabel("control step (cycle)")
    a.set_title(f"(a) velocity-field error ({stem.replace('_', ' ')})", loc="left")
    a.legend(**outside)
    b = axes[1]
    # The last row holds the final estimate only: its E columns are empty.
    e_hat, e_true = (_floats(data[key]) for key in ("E_estimated", "E_true_state"))
    steps = ~np.isnan(e_hat)
    b.plot(cycle[steps], e_hat[steps], marker="o", markersize=3.5, color="C0",
           label=r"MPC on $\hat x$ (MHE)")
    b.plot(cycle[steps], e_true[steps], marker="s", markersize=3, color="C3",
           label="MPC on the true x")
    b.set_ylabel(r"$E = P_\mathrm{thrust} / P_\mathrm{osc}$")
    b.set_xlabel("control step (cycle)")
    b.set_title("(b) swimming efficiency of the two loops", loc="left")
    b.legend(**outside)
    if coupled is not None:
        c = axes[2]
        c.plot(coupled["cycle"], 1e3 * coupled["eta_hat"], marker="o", markersize=3.5,
               color="C1", label=r"$\hat\eta$ (coupled MHE)")
        c.axhline(1e3 * ETA_TRUE, color="black", linestyle="--", linewidth=1.2,
                  label=r"$\eta_\mathrm{true}$")
        c.axhspan(0.99e3 * ETA_TRUE, 1.01e3 * ETA_TRUE, color="black", alpha=0.08,
                  label="±1 %")
        c.set_ylabel(r"$\hat\eta$ [$10^{-3}$ m$^2$/s]")
        c.set_xlabel("control step (cycle)")
        c.set_title(coupled_title, loc="left")
        c.legend(**outside)
    written = _save(fig, out / stem, formats)
    plt.close(fig)
    return written


SENSITIVITY_TAG = "_mpc_sensitivity_"


def swimmer_sensitivity_figure(csv_paths: Sequence[PathLike], out_dir: Optional[PathLike] = None,
                               formats: Sequence[str] = FORMATS) -> List[pathlib.Path]:
    """The MPC loop planning from a perturbed state (``swimmer_mhe --run sensitivity``), one panel
    per ``<stem>_mpc_sensitivity_<variant>.csv`` (the variant, e.g. ``adam1e-8``, is the panel's
    title): E per cycle, one line per relative state error ε. Written as
    ``<stem>_mpc_sensitivity.png``/``.svg`` beside the first CSV."""
    plt = _pyplot()
    paths = [pathlib.Path(p) for p in csv_paths]
    stem = paths[0].stem.split(SENSITIVITY_TAG)[0] + SENSITIVITY_TAG.rstrip("_")
    out = pathlib.Path(out_dir) if out_dir is not None else paths[0].parent
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(len(paths), 1, figsize=(7.6, 2.5 * len(paths)), squeeze=False,
                             gridspec_kw={"hspace": 0.5})
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "frameon": False}
    for k, (path, a) in enumerate(zip(paths, axes[:, 0])):
        data = read_csv(path)
        levels = sorted(set(data["level"]))
        for j, level in enumerate(levels):
            rows = data["level"] == level
            a.plot(data["cycle"][rows], data["E"][rows], marker="o" if level == 0 else ".",
                   markersize=3.5, color="black" if level == 0 else f"C{j}",
                   linewidth=1.8 if level == 0 else 1.0,
                   label="true state" if level == 0 else f"ε = {level:.0e}")
        a.set_ylabel(r"$E = P_\mathrm{thrust} / P_\mathrm{osc}$")
        a.set_xlabel("control step (cycle)")
        variant = path.stem.split(SENSITIVITY_TAG)[-1].replace("_", " ")
        a.set_title(f"({chr(ord('a') + k)}) planning from x + ε-error, {variant}", loc="left")
        a.legend(**outside)
    written = _save(fig, out / stem, formats)
    plt.close(fig)
    return written


CY_PARAMETERS = (("eta_0", r"$\eta_0$"), ("lambda", r"$\lambda$"), ("n", r"$n$"))


def swimmer_cy_figure(csv_paths: Sequence[PathLike], out_dir: Optional[PathLike] = None,
                      formats: Sequence[str] = FORMATS) -> List[pathlib.Path]:
    """Simultaneous Carreau–Yasuda estimation (``examples/swimmer_cy.rs``), one line per run
    (``swimmer_cy_<grid>_<variant>.csv``): (a) the condition number of the estimator's
    information over the cycles, (b) the largest relative error of (η0, λ, n) with the 5 % band,
    (c) E. Written as ``swimmer_cy_<grid>.png``/``.svg`` beside the first CSV. Noisy runs
    (``swimmer_cy_<grid>_noise_<level>_<variant>_s<seed>.csv``) get one figure per noise level,
    ``swimmer_cy_<grid>_noise_<level>``: one colour per variant, one marker per seed, and where
    a CSV has the standard errors for the applied noise (``se_known_*``), panel (b) draws the
    largest predicted relative spread dashed beside the error."""
    plt = _pyplot()
    paths = [pathlib.Path(p) for p in csv_paths]
    out = pathlib.Path(out_dir) if out_dir is not None else paths[0].parent
    out.mkdir(parents=True, exist_ok=True)
    grid = _cy_group(paths[0])
    # Tall enough for panel (b)'s legend (at most a line per run, one per predicted spread, 5 %).
    entries = len(paths) * (2 if "se_known_n" in read_csv(paths[0]) else 1) + 1
    height = max(7.6, 1.8 + 3 * 0.19 * entries)
    fig, (a, b, c) = plt.subplots(3, 1, figsize=(7.6, height), sharex=True,
                                  gridspec_kw={"hspace": 0.28})
    outside = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "frameon": False}
    variants: List[str] = []
    seeds: Dict[str, int] = {}
    for path in paths:
        data = read_csv(path)
        label = _variant_title(path.stem, f"swimmer_cy_{grid}_")
        # Seeds of one variant share its colour (a noisy run is one draw of several).
        variant = re.sub(r" s\d+$", "", label)
        if variant not in variants:
            variants.append(variant)
        marker = "osv^D<>"[seeds.get(variant, 0) % 7]
        seeds[variant] = seeds.get(variant, 0) + 1
        cycle, colour = data["cycle"], f"C{variants.index(variant)}"
        finite = np.isfinite(data["condition"])
        a.plot(cycle[finite], data["condition"][finite], marker=marker, markersize=3,
               color=colour, label=label)
        worst = np.max(np.abs(np.vstack([data[f"rel_{name}"] for name, _ in CY_PARAMETERS])),
                       axis=0)
        b.plot(cycle, worst, marker=marker, markersize=3, color=colour, label=label)
        if "se_known_n" in data:
            # Standard errors of (log η0, log λ, n): a log's is already relative; n's over n̂.
            spread = np.max(np.vstack([data["se_known_log_eta_0"], data["se_known_log_lambda"],
                                       data["se_known_n"] / np.abs(data["n"])]), axis=0)
            shown = np.isfinite(spread) & (spread > 0)
            if shown.any():
                # One legend entry per variant: its seeds' spreads share the colour.
                b.plot(cycle[shown], spread[shown], linestyle="--", linewidth=1.0,
                       color=colour, label=f"{variant}: predicted spread"
                       if seeds[variant] == 1 else "_nolegend_")
        c.plot(cycle, data["E"], marker="o", markersize=3, color=colour, label=label)
    a.set_yscale("log")
    a.set_ylabel(r"cond($J_\theta^\top J_\theta$)")
    a.set_title(r"(a) condition number of the information in $\theta$ = (log $\eta_0$, "
                r"log $\lambda$, $n$)", loc="left")
    a.legend(**outside)
    b.axhline(0.05, color="black", linestyle=":", linewidth=1.2, label="5 %")
    b.set_yscale("log")
    b.set_ylabel(r"max relative error of $\hat\eta_0, \hat\lambda, \hat n$")
    b.set_title("(b) parameter error", loc="left")
    b.legend(**outside)
    c.set_ylabel(r"$E = P_\mathrm{thrust} / P_\mathrm{osc}$")
    c.set_title("(c) swimming efficiency", loc="left")
    c.set_xlabel("MPC cycle (one estimator update each)")
    c.legend(**outside)
    written = _save(fig, out / f"swimmer_cy_{grid}", formats)
    plt.close(fig)
    return written


def _cy_group(path: pathlib.Path) -> str:
    """A Carreau–Yasuda run's figure: its grid, with ``_noise_<level>`` for noisy runs."""
    parts = path.stem[len("swimmer_cy_"):].split("_")
    if len(parts) > 3 and parts[1] == "noise":
        return "_".join(parts[:3])
    return parts[0]


def draw(paths: Iterable[PathLike], out_dir: Optional[PathLike] = None,
         offline_e: Optional[float] = None,
         formats: Sequence[str] = FORMATS) -> List[pathlib.Path]:
    """Every figure for the given CSV files or directories of them (``ipf_*.csv``,
    ``swimmer_*.csv``; the loss-history and offline side files are read with their run)."""
    files: List[pathlib.Path] = []
    for path in map(pathlib.Path, paths):
        files += sorted(path.glob("*.csv")) if path.is_dir() else [path]
    written: List[pathlib.Path] = []
    by_dir: Dict[pathlib.Path, Dict[str, pathlib.Path]] = {}
    for file in files:
        for variant in ("paper", "diffmpc"):
            if file.stem in (f"ipf_{variant}", f"ipf_{variant}_python"):
                by_dir.setdefault(file.parent, {})[variant] = file
    for directory, pair in by_dir.items():
        if len(pair) == 2:  # both variants: the side-by-side figure
            target = pathlib.Path(out_dir) if out_dir is not None else directory
            written += ipf_quality_figure({f"{k} solvers": pair[k] for k in ("paper", "diffmpc")},
                                          target / "ipf_quality", formats)
    # Carreau–Yasuda runs of one grid share a figure.
    cy: Dict[str, List[pathlib.Path]] = {}
    for file in files:
        if file.stem.startswith("swimmer_cy_"):
            cy.setdefault(_cy_group(file), []).append(file)
    for runs in cy.values():
        written += swimmer_cy_figure(runs, out_dir=out_dir, formats=formats)
    # Sensitivity runs of one stem share a figure too.
    sensitivity: Dict[str, List[pathlib.Path]] = {}
    for file in files:
        if SENSITIVITY_TAG in file.stem:
            sensitivity.setdefault(file.stem.split(SENSITIVITY_TAG)[0], []).append(file)
    for runs in sensitivity.values():
        written += swimmer_sensitivity_figure(runs, out_dir=out_dir, formats=formats)
    for file in files:
        if file.stem.startswith("swimmer_cy_") or SENSITIVITY_TAG in file.stem:
            continue
        name = file.stem
        # Side files, drawn with their run (an MHE run's coupled CSV with its _state.csv; a
        # coupled loop's own _state.csv is a run).
        if name.endswith("_loss_history") or name.endswith("_offline") \
                or ("_mhe" in name and "_coupled" in name and not name.endswith("_state")):
            continue
        if name.endswith("_state") and "_mhe" in name:
            written += swimmer_mhe_figure(file, out_dir=out_dir, formats=formats)
        elif name.startswith("ipf_"):
            written += ipf_figures(file, out_dir=out_dir, formats=formats)
        elif name.startswith("swimmer_"):
            written += swimmer_figure(file, out_dir=out_dir, offline_e=offline_e,
                                      formats=formats)
    return written


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m diffmpc.plots",
                                     description="Draw the paper's figures from example CSVs.")
    parser.add_argument("paths", nargs="+", help="CSV files or directories holding them")
    parser.add_argument("--out", help="directory for the figures (default: beside each CSV)")
    parser.add_argument("--offline-e", type=float,
                        help="the swimmer's offline reference efficiency (dashed line)")
    parser.add_argument("--formats", default=",".join(FORMATS),
                        help="comma-separated output formats (default: png,svg)")
    args = parser.parse_args(argv)
    written = draw(args.paths, args.out, args.offline_e, args.formats.split(","))
    if not written:
        print("no ipf_*.csv or swimmer_*.csv found", file=sys.stderr)
        return 1
    for path in written:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
