"""Kernel speed, side by side in one run: numba, pure Python, solve_ivp RK45, plain C.

Usage: python bench/bench_core.py [--preset NAME] [--repeats N] [--sim-seconds S] [--json]
(the same as `dea-twin bench`). Prints figures; asserts nothing.
"""
import sys

from dea_twin.cli import main

if __name__ == "__main__":
    sys.exit(main(["bench", *sys.argv[1:]]))
