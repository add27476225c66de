"""A soft IOC serving a simulated IPF beamline over Channel Access (pythonSoftIOC).

The machine is diffmpc's own embedded "ipf" plant, evaluated at a TRUE incoming beam that differs
from the nominal one (``--beam-factors``, default 0.75, 1.3, 1.25, 0.8 x nominal sigma_x,
sigma_px, sigma_y, sigma_py), with multiplicative Gaussian measurement noise
(``--noise``, default 1 %, reproducible from ``--seed``). The controller never sees the true
beam; it is printed at start so a test can compare the estimate with it.

PVs (prefix ``--prefix``, default ``IPF``), all SI:
  {P}:Q1:SP .. {P}:Q7:SP    quadrupole k1 setpoints [1/m^2], DRVL/DRVH = the drive limits
  {P}:Q1:RB .. {P}:Q7:RB    the k1 actually applied for the latest reading [1/m^2]
  {P}:SX_A, SY_A, .. SY_D   the 8 screen beam sizes of the latest reading [m]
  {P}:SCR_A:IN .. SCR_D:IN  1 while screen a..d is in the beam, 0 while it is retracted (its two
                           sizes then keep their old values: there is no new reading of them)
  {P}:COUNTER              ticks once per new reading, after all readbacks and sizes are posted

``--retract B@5`` retracts screen B during reading 5 (the counter's value) and puts it back for
the next; repeatable.

A reading is taken ``--settle-ms`` after a write completes a set of all 7 setpoints (magnets
settle; a burst of 7 puts gives one reading), ``--idle-ms`` after a lone write, and once at start. Stop it with SIGTERM/SIGINT; it also dies with its parent
(PR_SET_PDEATHSIG) and after ``--max-lifetime-s``, so it cannot outlive a test that forgot it.
"""

from __future__ import annotations

import argparse
import asyncio
import ctypes
import hashlib
import os
import pathlib
import signal
import sys
import threading

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent / "python"))

import diffmpc  # noqa: E402  (needs DIFFMPC_LIB or a built target/)
from softioc import asyncio_dispatcher, builder, softioc  # noqa: E402

SCREENS = ["SX_A", "SY_A", "SX_B", "SY_B", "SX_C", "SY_C", "SX_D", "SY_D"]
SCREEN_NAMES = "ABCD"
NU = 7


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", default="IPF")
    parser.add_argument("--beam-factors", default="0.75,1.3,1.25,0.8",
                        help="true beam / nominal beam for sigma_x, sigma_px, sigma_y, sigma_py")
    parser.add_argument("--noise", type=float, default=0.01,
                        help="relative standard deviation of the multiplicative noise")
    parser.add_argument("--seed", type=int, default=17)
    parser.add_argument("--settle-ms", type=float, default=5.0,
                        help="delay of a reading after all 7 setpoints were written")
    parser.add_argument("--idle-ms", type=float, default=500.0,
                        help="delay of a reading after a write that leaves some setpoints unwritten")
    parser.add_argument("--drive-limit", type=float, default=4.0, help="|k1| drive limit [1/m^2]")
    parser.add_argument("--max-lifetime-s", type=float, default=600.0)
    parser.add_argument("--retract", action="append", default=[], metavar="SCREEN@READING",
                        help="retract screen A-D during one reading (counter value): its IN flag "
                             "reads 0 and its sizes are not updated")
    args = parser.parse_args(argv)
    args.retracted = {}
    for spec in args.retract:
        screen, _, reading = spec.partition("@")
        if screen not in SCREEN_NAMES or not reading.isdigit():
            raise SystemExit(f"--retract: expected SCREEN@READING with SCREEN in A-D, got {spec!r}")
        args.retracted.setdefault(int(reading), set()).add(screen)
    return args


def die_with_parent():
    """The kernel kills this process when the one that started it exits (Linux only)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


class Machine:
    """The simulated beamline: applied setpoints in, noisy screen sizes out."""

    def __init__(self, args):
        self.plant = diffmpc.Plant.default("ipf")
        factors = np.array([float(f) for f in args.beam_factors.split(",")])
        if factors.shape != (4,) or not np.all(factors > 0):
            raise SystemExit(f"--beam-factors: need 4 positive factors, got {args.beam_factors!r}")
        self.theta_true = self.plant.nominal_theta() * factors
        self.applied = self.plant.nominal_input()
        self.noise = args.noise
        self.seed = args.seed
        self.readings_at = {}  # how often each exact setpoint vector was measured
        self.limit = args.drive_limit

    def measure(self) -> np.ndarray:
        y = self.plant.step(self.applied, self.theta_true)
        # The noise of a reading is a function of (seed, setpoints, how often these setpoints were
        # measured before), not of the reading's place in a stream: an extra reading taken while
        # only some of a burst of puts had landed (a loaded machine stretches the burst past the
        # settle time) does not shift the noise of the readings the controller uses, so a seeded
        # run is reproducible however the timing falls.
        key = self.applied.tobytes()
        repeat = self.readings_at.get(key, 0)
        self.readings_at[key] = repeat + 1
        digest = np.frombuffer(hashlib.sha256(key).digest(), dtype=np.uint32)
        rng = np.random.default_rng([self.seed, repeat, *digest])
        return y * (1.0 + self.noise * rng.standard_normal(y.size))


def build_records(args, machine, schedule_reading):
    builder.SetDeviceName(args.prefix)

    def setpoint_written(j):
        def on_update(value):
            # aoRecord has already clamped VAL to DRVL/DRVH; clamp again so the simulation
            # cannot be driven outside the limits by any path.
            machine.applied[j] = min(max(float(value), -machine.limit), machine.limit)
            schedule_reading(j)
        return on_update

    nominal = machine.applied.copy()
    setpoints = [builder.aOut(f"Q{j + 1}:SP", initial_value=nominal[j], DRVL=-args.drive_limit,
                              DRVH=args.drive_limit, EGU="1/m^2", PREC=6, always_update=True,
                              on_update=setpoint_written(j)) for j in range(NU)]
    readbacks = [builder.aIn(f"Q{j + 1}:RB", initial_value=nominal[j], EGU="1/m^2", PREC=6)
                 for j in range(NU)]
    sizes = [builder.aIn(name, EGU="m", PREC=7) for name in SCREENS]
    screens_in = [builder.boolIn(f"SCR_{s}:IN", ZNAM="OUT", ONAM="IN", initial_value=1)
                  for s in SCREEN_NAMES]
    counter = builder.longIn("COUNTER", initial_value=0)
    return setpoints, readbacks, sizes, screens_in, counter


def main(argv=None):
    args = parse_args(argv)
    die_with_parent()
    # The last guard: even if nobody stops it, the IOC leaves after its lifetime.
    threading.Timer(args.max_lifetime_s, lambda: os._exit(3)).start()

    machine = Machine(args)
    dispatcher = asyncio_dispatcher.AsyncioDispatcher()
    state = {"pending": None, "count": 0, "written": set()}

    def take_reading():
        state["pending"] = None
        state["written"].clear()
        y = machine.measure()
        out = args.retracted.get(state["count"] + 1, set())
        for record, value in zip(readbacks, machine.applied):
            record.set(float(value))
        for record, name in zip(screens_in, SCREEN_NAMES):
            record.set(0 if name in out else 1)
        for record, name, value in zip(sizes, SCREENS, y):
            if name[-1] not in out:  # a retracted screen gives no new reading
                record.set(float(value))
        state["count"] += 1
        counter.set(state["count"])  # last: a client that sees the tick sees the whole reading
        retracted = f" (screen {', '.join(sorted(out))} retracted)" if out else ""
        print(f"reading {state['count']}{retracted}", flush=True)

    def schedule_reading(j):
        # Runs on the dispatcher's event loop; restarts the timer on every write. A reading comes
        # settle_ms after a write that completes a set of all 7 magnets, so a controller's burst of
        # puts gives exactly one reading however far apart a loaded machine spreads the puts (no
        # reading ever mixes two setpoint vectors); a lone write (an operator moving one magnet)
        # is read after --idle-ms.
        state["written"].add(j)
        loop = asyncio.get_running_loop()
        if state["pending"] is not None:
            state["pending"].cancel()
        delay_ms = args.settle_ms if len(state["written"]) == NU else args.idle_ms
        state["pending"] = loop.call_later(delay_ms * 1e-3, take_reading)

    setpoints, readbacks, sizes, screens_in, counter = build_records(args, machine,
                                                                     schedule_reading)
    builder.LoadDatabase()
    softioc.iocInit(dispatcher, enable_pva=False)  # CA only: no PVA port to collide with
    dispatcher.loop.call_soon_threadsafe(take_reading)
    truth = ", ".join(f"{v:.6g}" for v in machine.theta_true)
    print(f"true beam theta = [{truth}] (sigma_x, sigma_px, sigma_y, sigma_py; m, rad)", flush=True)
    print(f"READY prefix={args.prefix} pid={os.getpid()}", flush=True)
    softioc.non_interactive_ioc()


if __name__ == "__main__":
    main()
