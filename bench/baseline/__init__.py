"""The kernels as of main 7aecb08, frozen: the baseline bench/bench_bank.py times beside the
current code in the same run.

``kernel.py`` and ``bank_kernel.py`` are ``git show 7aecb08:dea_twin/kernel.py`` and
``...:dea_twin/bank/kernel.py`` verbatim; ``integrate.py`` is that commit's
``dea_twin/integrate.py`` up to FixedStepDP5 (the step-size guard cut, imports made absolute,
the pure-kernel module renamed so it cannot shadow the current one). numba caches them here
like the package's own kernels (first run: about a minute of compiling).
"""
