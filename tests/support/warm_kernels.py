"""Compile the numba kernels into numba's on-disk cache before parallel test workers start.

On a fresh clone nothing is cached: without this, both workers (and the node processes
they start) would each compile the same kernels at once, for tens of CPU-seconds each.
``tests/conftest.py`` runs ``python -m support.warm_kernels single``, ``... bank``,
``... observer`` and ``... sensitivity`` side by side once per parallel session; a kernel whose cache is already newer than its source is
left alone. The calls are those of the tests and the node (held and waveform inputs,
sampled or not, with and without the error record); any other signature still compiles on
first use.
"""
from __future__ import annotations

import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "dea_twin"
#: kernel source → what warms it
SOURCES = {"single": PACKAGE / "kernel.py", "bank": PACKAGE / "bank" / "kernel.py",
           "observer": PACKAGE / "observer" / "_kernels.py",
           "sensitivity": PACKAGE / "calibration" / "sensitivity.py"}


def is_cached(which: str) -> bool:
    """True when numba's cache index of the `which` kernel is newer than its source."""
    src = SOURCES[which]
    idx = list((src.parent / "__pycache__").glob(f"{src.stem}.*.nbi"))
    return bool(idx) and min(p.stat().st_mtime for p in idx) >= src.stat().st_mtime


def warm(which: str) -> None:
    import numpy as np

    from dea_twin.config import resolve
    from dea_twin.integrate import FixedStepDP5
    from dea_twin.signals import parse_waveform
    from dea_twin.simulate import simulate

    p = resolve("vhb4910").params
    if which == "single":
        ig = FixedStepDP5(p, 1e-4)
        ig.advance_held(3000.0, 50)
        ig.advance_held(np.full(50, 2000.0), stride=7, store_err=True)
        ig.advance_waveform(parse_waveform("sine:offset=2000,amplitude=2000,freq=1"), 50,
                            stride=10, store_err=True)
        simulate(p, parse_waveform("step:level=3000,at=0"), 0.01, 1e-4, 0.005)
    elif which == "observer":
        from dea_twin.model import pack
        from dea_twin.observer import _kernels as K
        y = np.array([3.05, 0.0, 3.0, 3.0, 3.0])
        A = np.zeros((7, 7))
        K.aug_jacobian(y, 2000.0, pack(p), np.array([0, 1], dtype=np.int64), np.ones(2), A)
        C = np.eye(7)
        K.propagate_cov(A, np.full(7, 1e-6), 1e-4, 20, C)
        K.joseph_update(np.zeros(7), C, 0.1, 1e-6)
        K.is_spd(C)
    elif which == "sensitivity":
        from dea_twin.calibration import sensitivity as S
        from dea_twin.model import P_SIZE, pack
        from dea_twin.tableau import DORMAND_PRINCE
        A, B, _, E = DORMAND_PRINCE.arrays()
        y, nd = np.array([3.0, 0.0, 3.0, 3.0, 3.0]), 2
        S.run_held(y, np.zeros(5 * nd), np.full(20, 2000.0), 1e-4, pack(p), np.zeros(P_SIZE * nd),
                   nd, A, B, E, 5, np.zeros(4), np.zeros(4 * nd))
        S.rhs5_partials(3.0, 0.0, 3.0, 3.0, 3.0, 2000.0, pack(p))
    else:
        from dea_twin.bank import BankIntegrator
        bank = BankIntegrator([p, p.replace(mu_alpha_Pa=16000.0)], 1e-4)
        bank.advance_held(np.array([1000.0, 2000.0]), 50)
        bank.advance_held(np.array([3000.0, 0.0]), 50, stride=10)


if __name__ == "__main__":
    warm(sys.argv[1])
