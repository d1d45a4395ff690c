"""Write the synthetic tensile tests in this folder (run from the repository root).

Not measurements: a VHB-like film computed with the uniaxial KV-GM law (film dashpot
law) from known parameters, plus Gaussian noise of 0.2 kPa (seed 2026); the loading–unloading tests end
where the stress returns to zero. The material
has the vhb4910 preset's moduli with a softer Gent lock (J_alpha = 60, J_beta = 40,
mu_alpha = 12 kPa) and small-strain relaxation times 0.6074, 6.56, 61.25 s.

    .venv/bin/python tests/data/calibration/make_synthetic.py
"""
from pathlib import Path

import numpy as np

from dea_twin.calibration import tensile as T
from dea_twin.config import load_preset

HERE = Path(__file__).resolve().parent
FILES = {
    "cycle_rate0p01.csv": "cycle:max=3,rate=0.01,dt=1",
    "cycle_rate0p03.csv": "cycle:max=3,rate=0.03,dt=0.5",
    "cycle_rate0p05.csv": "cycle:max=3.5,rate=0.05,dt=0.25",
    "relax_2p5.csv": "relax:to=2.5,rate=0.5,hold=150,dt=0.25",
    "heldout_cycle_rate0p02.csv": "cycle:max=2.5,rate=0.02,dt=0.5",
}


def truth():
    base = load_preset("vhb4910").params
    return base.replace(tau_beta_s=list(T.twin_tau_s((0.6074, 6.56, 61.25), base.lambda0)),
                        J_alpha=60.0, J_beta=40.0, mu_alpha_Pa=12e3)


def main() -> None:
    p = truth()
    rng = np.random.default_rng(2026)
    for name, spec in FILES.items():
        t, lam = T.parse_history(spec)
        s = T.simulate_tensile(p, t, lam, law="film").stress_Pa / 1e3 + rng.normal(0.0, 0.2, t.size)
        if spec.startswith("cycle"):
            # like a real test, unloading ends where the force returns to zero (the film
            # would buckle rather than carry compression)
            peak = int(np.argmax(lam))
            neg = np.nonzero(s[peak:] <= 0.0)[0]
            if neg.size:
                t, lam, s = t[:peak + neg[0]], lam[:peak + neg[0]], s[:peak + neg[0]]
        rows = "".join(f"{a:.6g},{b:.8g},{c:.4f}\n" for a, b, c in zip(t.tolist(), lam.tolist(),
                                                                        s.tolist()))
        (HERE / name).write_text("t_s,stretch,nominal_stress_kPa\n" + rows)


if __name__ == "__main__":
    main()
