"""Compile the numba kernels into numba's on-disk cache before parallel test workers start.

On a fresh clone nothing is cached: without this, both workers (and the node processes
they start) would each compile the same kernels at once, for tens of CPU-seconds each.
``tests/conftest.py`` runs ``python -m support.warm_kernels single``, ``... bank``,
``... observer`` and ``... sensitivity`` side by side once per parallel session; a kernel
whose cache is already newer than its source is left alone. The calls are those of the tests and the node (held and waveform inputs,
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
    """The package's own warm-up (``dea-twin warmup``), for the single twin also the calls of
    ``simulate``, and the fit's sensitivity kernel (which ``dea-twin warmup`` leaves to the fit)."""
    if which == "sensitivity":
        import numpy as np

        from dea_twin.calibration import sensitivity as S
        from dea_twin.config import resolve
        from dea_twin.model import P_SIZE, pack
        from dea_twin.tableau import DORMAND_PRINCE
        p = resolve("vhb4910").params
        A, B, _, E = DORMAND_PRINCE.arrays()
        y, nd = np.array([3.0, 0.0, 3.0, 3.0, 3.0]), 2
        S.run_held(y, np.zeros(5 * nd), np.full(20, 2000.0), 1e-4, pack(p), np.zeros(P_SIZE * nd),
                   nd, A, B, E, 5, np.zeros(4), np.zeros(4 * nd))
        S.rhs5_partials(3.0, 0.0, 3.0, 3.0, 3.0, 2000.0, pack(p))
        return
    from dea_twin.jitcache import warm as warm_set
    warm_set("twin" if which == "single" else which)
    if which == "single":
        from dea_twin.config import resolve
        from dea_twin.signals import parse_waveform
        from dea_twin.simulate import simulate
        simulate(resolve("vhb4910").params, parse_waveform("step:level=3000,at=0"), 0.01, 1e-4,
                 0.005)


if __name__ == "__main__":
    warm(sys.argv[1])
