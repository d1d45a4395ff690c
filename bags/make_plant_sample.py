"""Write ``bags/plant_drift_200hz.mcap``: a plant recording with measurements, for `dea-twin estimate`.

What the live node records with ``estimator:=true`` while a real actuator is measured,
made offline and reproducibly (seeded noise, fixed stamps), as ``dea-twin demo --observe``
stages it: the twin (preset vhb4910, dt = 1e-4 s) driven by a 0.5 Hz sine 2000 ± 1000 V
sampled at 500 Hz (the applied inputs), its open-loop ``state`` at 500 Hz, and a plant with
the same parameters whose μ_α drops to 80 % at t = 2 s, its stretch measured at 200 Hz with
σ = 1e-3 on ``/measurement`` (sensor_msgs/JointState, entry ``stretch``), each arriving
10 ms after its stamp. The metadata holds the observer settings (track ``mu_alpha_scale``).

    .venv/bin/python bags/make_plant_sample.py [OUT.mcap]
"""
from __future__ import annotations

import sys
from pathlib import Path

from dea_twin.config import resolve
from dea_twin.observer.filter import ObserverConfig
from dea_twin.observer.plant import simulate_plant, sine_commands, write_plant_bag

DURATION_S = 4.0
EPOCH_NS = 1_766_000_000_000_000_000      # a fixed wall-clock epoch: the same messages every run
SIGMA = 1e-3


def main(out: str) -> int:
    rp = resolve("vhb4910")
    dt = rp.recommended_dt_s
    n = int(round(DURATION_S / dt))
    cmds = sine_commands(n, dt, every=20, mean_V=2000.0, amp_V=1000.0, freq_Hz=0.5)
    run = simulate_plant(rp.params, dt, n, cmds, measure_every=50, noise_std=SIGMA, seed=22,
                         epoch_ns=EPOCH_NS, drift=((n // 2, {"mu_alpha_scale": 0.8}),))
    cfg = ObserverConfig(measurement_noise=SIGMA, estimate_params=("mu_alpha_scale",))
    st = write_plant_bag(out, rp, run, arrival_delay_ns=10_000_000, observer=cfg.as_dict(),
                         state_every=20)
    if st.level != 0:
        print(f"make_plant_sample: error: {st.message}", file=sys.stderr)
        return 1
    print(f"wrote {out}: {len(run.values)} measurements, {len(cmds)} applied inputs, "
          f"{Path(out).stat().st_size} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else
                  str(Path(__file__).resolve().parent / "plant_drift_200hz.mcap")))
