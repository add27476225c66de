"""diffmpc from Python: MPC and parameter estimation with differentiable physics simulators,
over the C ABI of ``libdiffmpc.so.0`` (``include/diffmpc.h``).

    import numpy as np
    import diffmpc

    plant = diffmpc.Plant({"kind": "linear", "A": [[0.9]], "B": [[0.5]], "C": [[1.0]],
                           "parameters": ["B.0.0"]})
    u_seq = np.full((10, 1), 0.2)                       # steps x nu
    y, x_final = plant.rollout(u_seq, plant.nominal_theta())
    u_bar, theta_bar, x0_bar = plant.gradient(u_seq, plant.nominal_theta(), y_bar=y)

Every failing call raises :class:`DiffmpcError` carrying the library's :class:`Status` and
message. Solves return a :class:`SolveInfo` whose ``status`` is a :class:`SolveStatus`.
The installed package carries its own copy of the library; ``$DIFFMPC_LIB`` (the library file
or its directory) overrides it. The raw bindings are :data:`lib` (a ``ctypes.CDLL`` with
``argtypes``/``restype`` set for every exported function, listed in :data:`FUNCTIONS`).
Figures of the examples' CSV files: :mod:`diffmpc.plots` (needs matplotlib).
"""

from __future__ import annotations

from ._library import (FUNCTIONS, SIZE_MAX, DmpcCustomTerm, DmpcDims, DmpcEstimatorOptions,
                       DmpcIdentifiability, DmpcMheOptions,
                       DmpcMpcOptions, DmpcSolveInfo, lib, library_path)
from .callback_plant import CallbackPlant, check_gradient
from .estimator import Diagnostics, Estimator, EstimatorSolver, Reparameterization
from .mhe import Mhe, MheSolver
from .mpc import Mpc, MpcSolver
from .plant import Dims, Plant
from .status import DiffmpcError, SolveInfo, SolveStatus, Status, last_error_message

__all__ = [
    "Plant", "Dims", "CallbackPlant", "check_gradient", "Mhe", "MheSolver", "Mpc", "MpcSolver", "Estimator", "Diagnostics", "EstimatorSolver", "Reparameterization",
    "Status", "SolveStatus", "SolveInfo", "DiffmpcError", "last_error_message",
    "version", "abi_version", "lib", "library_path", "FUNCTIONS", "SIZE_MAX",
    "DmpcDims", "DmpcSolveInfo", "DmpcMpcOptions", "DmpcEstimatorOptions", "DmpcCustomTerm",
    "DmpcIdentifiability",
]


def version() -> str:
    """The library's version (Cargo.toml's), e.g. ``"0.1.0"``."""
    return lib.dmpc_version().decode()


def abi_version() -> int:
    """The ABI number, which is also the soname's (``libdiffmpc.so.<abi>``)."""
    return lib.dmpc_abi_version()


__version__ = version()
