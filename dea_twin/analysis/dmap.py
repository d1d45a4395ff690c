"""Stability maps: the per-frequency analysis over a grid of cases, locally or on Dask.

A case is one (frequency, amplitude) pair; :func:`analyse_case` returns its row
(the sweep keys plus ``max_floquet_abs``), without traces, so results are small
to ship between workers. :func:`run_local` and :func:`run_dask` call the same
function and give the same numbers (the kernel is deterministic).
"""
from __future__ import annotations

import contextlib
import math
import os
from typing import Sequence

from ..model import Params
from .sweep import METRIC_KEYS, analyse_frequency

__all__ = ["MAP_KEYS", "make_cases", "analyse_case", "run_local", "run_dask"]

#: ``breakdown_margin_max``: the largest E/E_B on the periodic orbit; ``failure``: the status
#: (``dielectric_breakdown``, ``gent_lock``, ...) of a run from rest that failed, else empty:
#: where the operating envelope ends.
MAP_KEYS = METRIC_KEYS + ("max_floquet_abs", "breakdown_margin_max", "failure")


def make_cases(freqs_hz: Sequence[float], amplitudes_V: Sequence[float]) -> list[tuple[float, float]]:
    """All (f, amplitude) pairs, amplitude-major."""
    if not freqs_hz or not amplitudes_V:
        raise ValueError("`freqs_hz` and `amplitudes_V` must not be empty")
    return [(float(f), float(a)) for a in amplitudes_V for f in freqs_hz]


def analyse_case(params: Params, freq_hz: float, amplitude_V: float, offset_V: float,
                 dt_max_s: float, options: dict | None = None) -> dict:
    """One map cell: :func:`~.sweep.analyse_frequency` without traces, as a row."""
    res = analyse_frequency(params, freq_hz, offset_V=offset_V, amplitude_V=amplitude_V,
                            dt_max_s=dt_max_s, keep_traces=False, **(options or {}))
    row = dict(res.row)
    mu = row["floquet_abs"]
    row["max_floquet_abs"] = max(mu) if mu else math.nan
    row["breakdown_margin_max"] = res.extra.get("breakdown_margin_max", math.nan)
    row["failure"] = res.extra.get("failure", "")
    return row


def run_local(params: Params, cases, *, offset_V: float, dt_max_s: float,
              options: dict | None = None) -> list[dict]:
    """Every case in this process, in order."""
    return [analyse_case(params, f, a, offset_V, dt_max_s, options) for f, a in cases]


@contextlib.contextmanager
def dask_client(client=None, scheduler: str | None = None, n_workers: int | None = None):
    """The Dask client to use: `client` as given, one on `scheduler`, or one on a local
    cluster of `n_workers` single-threaded workers (default: CPUs); what it opened, it closes."""
    from dask.distributed import Client, LocalCluster
    own_cluster = own_client = None
    try:
        if client is None:
            if scheduler:
                own_client = client = Client(scheduler)
            else:
                own_cluster = LocalCluster(n_workers=n_workers or os.cpu_count() or 1,
                                           threads_per_worker=1, dashboard_address=None)
                own_client = client = Client(own_cluster)
        yield client
    finally:
        if own_client is not None:
            own_client.close()
        if own_cluster is not None:
            own_cluster.close()


def run_dask(params: Params, cases, *, offset_V: float, dt_max_s: float,
             options: dict | None = None, scheduler: str | None = None, client=None,
             n_workers: int | None = None) -> list[dict]:
    """Every case on a Dask cluster; results in the order of `cases`.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``).
    client : distributed.Client, optional
        An existing client (takes precedence; not closed here).
    n_workers : int, optional
        Workers of the local cluster started when neither is given (default: CPUs).
    """
    with dask_client(client, scheduler, n_workers) as c:
        # the parameters go to the workers once, not once per case
        p_future = c.scatter(params, broadcast=True)
        futs = [c.submit(analyse_case, p_future, f, a, offset_V, dt_max_s, options, pure=False)
                for f, a in cases]
        return c.gather(futs)
