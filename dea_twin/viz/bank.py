"""The Rerun views of a recorded bank: one actuator in full, and a summary of all stretches.

A bank bag (one ``state`` topic holding N actuators, see :mod:`dea_twin.runtime.layout`)
is shown as

* the selected actuator's views, exactly those of a single twin
  (:mod:`dea_twin.viz.blueprint`), under ``/<name>`` (or ``ROOT/<name>`` with ``--root``):
  ``/<name>/series/voltage``, ``/<name>/phase/trail``, ``/<name>/hysteresis/...``, …;
* a summary of the stretches under ``/bank`` (``ROOT/bank``): ``/bank/stretch/<name>``,
  one λ series per actuator (Scalars, every state row), in one time-series view across
  the top of the default blueprint. For a bank of more than :data:`MAX_SUMMARY_SERIES`
  actuators, that many are drawn (evenly spread over the bank's order, the first, the
  last and the selected one among them) and ``/bank/stretch_range/min``, ``/mean``,
  ``/max`` give the envelope of all N at each state time, so the view stays readable
  and cheap whatever N.

The series are coloured along the bank's order, blue (first) to red (last), so a
travelling wave reads as a colour sweep; the selected actuator's line is drawn wider; the
legend is shown for up to :data:`LEGEND_MAX` series.
"""
from __future__ import annotations

import colorsys

import numpy as np

from .blueprint import EntityPaths, default_blueprint

__all__ = ["MAX_SUMMARY_SERIES", "LEGEND_MAX", "SUMMARY", "view_layout", "actuator_paths",
           "summary_selection", "log_summary", "bank_blueprint"]

#: Most per-actuator series in the summary view.
MAX_SUMMARY_SERIES = 32
#: The summary shows a legend up to this many series (beyond, the colours say the order).
LEGEND_MAX = 12
#: The summary's entity below the root.
SUMMARY = "bank"


def _join(root: str | None, leaf: str) -> str:
    base = "/" + str(root or "").strip().strip("/")
    return (base.rstrip("/") + "/" + leaf) if base != "/" else "/" + leaf


def actuator_paths(root: str | None, name: str) -> EntityPaths:
    """The entity paths of actuator `name` of a bank: ``ROOT/<name>`` (``/<name>``)."""
    return EntityPaths(_join(root, name))


def view_layout(data, root: str | None = None, *, all_actuators: bool = False):
    """(EntityPaths, summary root or None, blueprint) for a bag read by
    :func:`~dea_twin.viz.bagview.read_bag`.

    A single twin: its root is `root`, else the namespace, else ``/dea`` (as always).
    A bank: the selected actuator under ``ROOT/<name>`` and the summary under ``ROOT/bank``
    (``/<name>`` and ``/bank`` without a root); with `all_actuators`, the blueprint has
    one tab per actuator (the selected one open) below the summary.
    """
    with_stresses = data.stresses is not None
    outputs = tuple(data.topics) if data.outputs is not None else ()   # the output topics recorded
    if not data.actuators:
        paths = EntityPaths(root or data.namespace or "/dea")
        return paths, None, default_blueprint(paths, with_stresses=with_stresses, outputs=outputs)
    paths = actuator_paths(root, data.actuator)
    summary = _join(root, SUMMARY)
    n = len(data.actuators)
    shown = summary_selection(n, data.actuators.index(data.actuator)).size
    tabs = [actuator_paths(root, a) for a in data.actuators] if all_actuators else None
    return paths, summary, bank_blueprint(paths, summary, n_actuators=n, n_shown=shown,
                                          with_stresses=with_stresses, tabs=tabs, outputs=outputs)


def summary_selection(n: int, selected: int = 0, max_series: int = MAX_SUMMARY_SERIES) -> np.ndarray:
    """Indices of the actuators drawn in the summary: all when ``n <= max_series``, else
    ``max_series`` spread evenly over 0..n-1 with `selected` among them."""
    if n <= max_series:
        return np.arange(n)
    idx = np.unique(np.round(np.linspace(0, n - 1, max_series - 1)).astype(np.int64))
    return np.union1d(idx, [int(selected)])


def _colour(i: int, n: int) -> tuple[int, int, int]:
    h = 0.66 * (1.0 - i / max(1, n - 1))  # blue (first) .. red (last)
    r, g, b = colorsys.hsv_to_rgb(h, 0.85, 0.85)
    return int(r * 255), int(g * 255), int(b * 255)


def log_summary(rec, data, root: str, *, max_series: int = MAX_SUMMARY_SERIES) -> dict:
    """Log the summary of a bank bag's stretches under `root` (see the module docstring).

    Returns
    -------
    dict
        ``actuators`` (N), ``series`` (how many drawn), ``envelope`` (whether the
        min/mean/max of all were logged).
    """
    import rerun as rr

    from .writer import _time

    names = list(data.actuators)
    lam = np.asarray(data.bank_stretch, dtype=float)
    n = len(names)
    sel = names.index(data.actuator)
    idx = summary_selection(n, sel, max_series)
    t = np.asarray(data.t_s, dtype=float)
    index = _time(t)
    for j in idx.tolist():
        path = f"{root}/stretch/{names[j]}"
        rec.log(path, rr.SeriesLines(names=names[j], colors=[_colour(j, n)],
                                     widths=[2.5 if j == sel else 1.0]), static=True)
        rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=lam[:, j]))
    envelope = n > idx.size and t.size > 0
    if envelope:
        finite = np.isfinite(lam)
        any_ = finite.any(axis=1)
        with np.errstate(invalid="ignore"):
            lo = np.where(any_, np.nanmin(np.where(finite, lam, np.inf), axis=1), np.nan)
            hi = np.where(any_, np.nanmax(np.where(finite, lam, -np.inf), axis=1), np.nan)
            mean = np.where(any_, np.where(finite, lam, 0.0).sum(axis=1)
                            / np.maximum(finite.sum(axis=1), 1), np.nan)
        for key, vals, colour in (("min", lo, (90, 90, 90)), ("mean", mean, (20, 20, 20)),
                                  ("max", hi, (90, 90, 90))):
            path = f"{root}/stretch_range/{key}"
            rec.log(path, rr.SeriesLines(names=f"{key} of all {n}", colors=[colour], widths=[1.5]),
                    static=True)
            rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=vals))
    return {"actuators": n, "series": int(idx.size), "envelope": bool(envelope)}


def bank_blueprint(paths: EntityPaths, summary_root: str, *, n_actuators: int, n_shown: int,
                   with_stresses: bool = True, tabs: list[EntityPaths] | None = None,
                   outputs=None):
    """The default blueprint of the selected actuator (`paths`), below a summary view of the
    stretches; with `tabs`, one tab per actuator's paths, the selected one open. `outputs`:
    the output topics shown (as in :func:`~dea_twin.viz.blueprint.default_blueprint`)."""
    import rerun.blueprint as rrb

    if n_shown >= n_actuators:
        title = f"stretch λ of all {n_actuators} actuators"
    else:
        title = (f"stretch λ of {n_shown} of {n_actuators} actuators, with min/mean/max of all")
    name = paths.root.rsplit("/", 1)[-1]
    if tabs:
        parts = []
        for p in tabs:
            c = default_blueprint(p, with_stresses=with_stresses, outputs=outputs).root_container
            c.name = p.root.rsplit("/", 1)[-1]
            parts.append(c)
        below = rrb.Tabs(*parts, active_tab=[p.root for p in tabs].index(paths.root))
        where = "below: one tab per actuator"
    else:
        below = default_blueprint(paths, with_stresses=with_stresses, outputs=outputs).root_container
        where = f"below: {name}"
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.TimeSeriesView(origin=summary_root, name=f"{title} ({where})",
                               plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop,
                                                          visible=n_shown <= LEGEND_MAX)),
            below,
            row_shares=[1.4, 3],
        ),
        collapse_panels=True,
    )
