"""Cheetah 0.8.4's side of benches/beam_particles.rs (run outside CI, CPU torch):
10^5 Gaussian particles through the IPF line (data/ipf/plant.json), forward (the 8 sizes at the
diagnostics) and gradient (backward of the summed sizes to the 7 quadrupole k1), and one
SpaceChargeKick (32³ grid) on the same particles carrying 1 nC. Prints the median wall and CPU
time per call over `REPEATS` calls."""

import json
import pathlib
import statistics
import time

import numpy as np
import torch

import cheetah
from cheetah import Species

ROOT = pathlib.Path(__file__).resolve().parents[2]
F64 = torch.float64
REPEATS = 7


def t(v, grad=False):
    return torch.tensor(v, dtype=F64, requires_grad=grad)


def main():
    config = json.loads((ROOT / "data" / "ipf" / "plant.json").read_text())
    b = config["beam"]
    sigma = [b[k] for k in ["sigma_x", "sigma_px", "sigma_y", "sigma_py", "sigma_tau", "sigma_p"]]
    rng = np.random.default_rng(1)
    z = rng.standard_normal((100_000, 6)) * np.asarray(sigma)
    particles = t(np.hstack([z, np.ones((100_000, 1))]))
    species = Species("proton", dtype=F64)
    energy = t(config["energy_ev"])

    def run(with_grad):
        k1s, elements = [], []
        for e in config["elements"]:
            if e["type"] == "drift":
                elements.append(cheetah.Drift(length=t(e["length"]), dtype=F64))
            elif e["type"] == "quadrupole":
                k1 = t(e["k1"], grad=with_grad)
                k1s.append(k1)
                elements.append(cheetah.Quadrupole(length=t(e["length"]), k1=k1, dtype=F64))
            elif e["type"] == "dipole":
                elements.append(cheetah.Dipole(
                    length=t(e["length"]), angle=t(e.get("angle", 0.0)),
                    dipole_e1=t(e.get("e1", 0.0)), dipole_e2=t(e.get("e2", 0.0)),
                    fringe_integral=t(e.get("fint", 0.0)), gap=t(e.get("gap", 0.0)), dtype=F64))
            else:
                elements.append(cheetah.Marker(name=e["name"]))
        beam = cheetah.ParticleBeam(particles, energy, species=species, dtype=F64)
        sizes = []
        for element in elements:
            beam = element.track(beam)
            if isinstance(element, cheetah.Marker):
                sizes += [beam.sigma_x, beam.sigma_y]
        total = torch.stack(sizes).sum()
        if with_grad:
            total.backward()
        return total

    kick = cheetah.SpaceChargeKick(effect_length=t(0.5), grid_shape=(32, 32, 32), dtype=F64)
    charged = cheetah.ParticleBeam(particles, energy, species=species, dtype=F64,
                                   particle_charges=torch.full((100_000,), 1e-9 / 1e5, dtype=F64))

    cases = [("ipf_1e5_forward", lambda: run(False)), ("ipf_1e5_gradient", lambda: run(True)),
             ("space_charge_kick_1e5_32cubed", lambda: kick.track(charged))]
    for label, call in cases:
        walls, cpus = [], []
        for _ in range(REPEATS):
            w0, c0 = time.perf_counter(), time.process_time()
            call()
            walls.append(time.perf_counter() - w0)
            cpus.append(time.process_time() - c0)
        print(f"cheetah {cheetah.__version__} torch {torch.__version__} threads {torch.get_num_threads()}: "
              f"{label}: median wall {1e3 * statistics.median(walls):.1f} ms, "
              f"CPU {1e3 * statistics.median(cpus):.1f} ms")


if __name__ == "__main__":
    main()
