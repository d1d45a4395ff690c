"""Entity paths, series styles and the default blueprint of the twin's Rerun views.

Every view logs under one root (``/dea`` by default, or the ROS namespace of the
actuator, e.g. ``/dea1``), so that several actuators can share a viewer:

=====================================  ==========================================
entity                                  content
=====================================  ==========================================
``ROOT/series/voltage``                 U (V), Scalars
``ROOT/series/stretch``                 λ (-), Scalars
``ROOT/series/stretch_rate``            dλ/dt (1/s), Scalars
``ROOT/series/xi/1`` … ``/3``           ξ1..ξ3 (-), Scalars
``ROOT/stress/electrostatic`` …         stresses (Pa), Scalars (when given)
``ROOT/<channel.rerun_path>``          each channel of an output topic of
                                        :data:`dea_twin.runtime.layout.CHANNELS`
                                        (``ROOT/electrical/<name>``; default
                                        ``ROOT/series/<name>``), Scalars; one view
                                        per channel, grouped by topic
``ROOT/phase/trail``                    LineStrips2D, the last `trail_s` of (λ, dλ/dt)
``ROOT/phase/state``                    Points2D, the current (λ, dλ/dt)
``ROOT/phase/axes``                     LineStrips2D: frame and ticks (``/grid``,
                                        ``/labels``: grid lines, tick labels, titles)
``ROOT/hysteresis/current``             LineStrips2D, (U, λ) since the last cycle start
``ROOT/hysteresis/previous``            LineStrips2D, (U, λ) of the last full cycle
``ROOT/hysteresis/state``               Points2D, the current (U, λ)
``ROOT/hysteresis/axes``                as for the phase portrait
``ROOT/poincare/points``                Points2D, (λ, dλ/dt) at each cycle start
``ROOT/poincare/axes``                  as for the phase portrait
``ROOT/diagnostics/level``              0 OK, 1 WARN, 2 ERROR, 3 STALE, Scalars
``ROOT/diagnostics/real_time_factor``   Scalars
``ROOT/diagnostics/log``                TextLog of the diagnostic messages
=====================================  ==========================================

All of them are on the ``sim_time`` timeline (a duration, seconds of simulated
time). The 2-D data are logged in physical units. Every entity of a 2-D view
(data and axes) also has a ``Transform3D`` that maps the view's data box onto one
fixed display rectangle (see :mod:`dea_twin.viz.axes`); the blueprint gives each
2-D view the same ``VisualBounds2D`` around that rectangle, so the axes, ticks and
labels are always in view and the curves are neither clipped nor squashed.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["TIMELINE", "EntityPaths", "default_blueprint", "output_views", "SERIES_STYLE", "STRESS_NAMES",
           "LEVEL_NAMES", "VIEW_AXES"]

#: The timeline every entity is logged on (seconds of simulated time, a duration).
TIMELINE = "sim_time"

#: Names of the four stresses of :func:`dea_twin.model.stresses`, in order.
STRESS_NAMES = ("electrostatic", "branch_1", "branch_2", "branch_3")

#: diagnostic_msgs/DiagnosticStatus levels, and the TextLog level each maps to.
LEVEL_NAMES = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}

#: (series name, RGB colour) per time-series entity key.
SERIES_STYLE = {
    "voltage": ("U [V]", (230, 120, 30)),
    "stretch": ("λ", (40, 120, 220)),
    "stretch_rate": ("dλ/dt [1/s]", (40, 170, 90)),
    "xi1": ("ξ1", (200, 60, 60)),
    "xi2": ("ξ2", (150, 80, 200)),
    "xi3": ("ξ3", (90, 90, 90)),
    "electrostatic": ("electrostatic [Pa]", (230, 120, 30)),
    "branch_1": ("branch 1 [Pa]", (200, 60, 60)),
    "branch_2": ("branch 2 [Pa]", (150, 80, 200)),
    "branch_3": ("branch 3 [Pa]", (90, 90, 90)),
    "level": ("level", (220, 60, 60)),
    "real_time_factor": ("real-time factor", (40, 120, 220)),
}


#: Per 2-D view: x-axis title, y-axis title, smallest (x, y) span of its box, padding
#: (fraction of the span on each side).
VIEW_AXES = {
    "phase": ("stretch λ [–]", "dλ/dt [1/s]", (1e-3, 1e-3), 0.06),
    "hysteresis": ("voltage U [V]", "stretch λ [–]", (1.0, 1e-3), 0.06),
    "poincare": ("stretch λ [–]", "dλ/dt [1/s]", (1e-3, 1e-3), 0.15),
}


def _clean_root(root: str) -> str:
    root = "/" + str(root).strip().strip("/")
    if root == "/":
        raise ValueError("`root` must name an entity below '/', e.g. '/dea'")
    return root


@dataclass(frozen=True)
class EntityPaths:
    """The entity paths under one root (see the module docstring for the table)."""

    root: str = "/dea"

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", _clean_root(self.root))

    # time series
    @property
    def series(self) -> str:
        return f"{self.root}/series"

    @property
    def voltage(self) -> str:
        return f"{self.root}/series/voltage"

    @property
    def stretch(self) -> str:
        return f"{self.root}/series/stretch"

    @property
    def stretch_rate(self) -> str:
        return f"{self.root}/series/stretch_rate"

    def xi(self, i: int) -> str:
        """Path of ξ_i, i = 1, 2, 3."""
        return f"{self.root}/series/xi/{i}"

    @property
    def stress(self) -> str:
        return f"{self.root}/stress"

    def stress_of(self, name: str) -> str:
        return f"{self.root}/stress/{name}"

    # 2-D views
    @property
    def phase(self) -> str:
        return f"{self.root}/phase"

    @property
    def phase_trail(self) -> str:
        return f"{self.root}/phase/trail"

    @property
    def phase_state(self) -> str:
        return f"{self.root}/phase/state"

    @property
    def hysteresis(self) -> str:
        return f"{self.root}/hysteresis"

    @property
    def hysteresis_current(self) -> str:
        return f"{self.root}/hysteresis/current"

    @property
    def hysteresis_previous(self) -> str:
        return f"{self.root}/hysteresis/previous"

    @property
    def hysteresis_state(self) -> str:
        return f"{self.root}/hysteresis/state"

    @property
    def poincare(self) -> str:
        return f"{self.root}/poincare"

    @property
    def poincare_points(self) -> str:
        return f"{self.root}/poincare/points"

    def axes(self, view: str) -> str:
        """The axes of 2-D view `view` (``phase``, ``hysteresis`` or ``poincare``)."""
        if view not in VIEW_AXES:
            raise ValueError(f"`view` must be one of {sorted(VIEW_AXES)}, got {view!r}")
        return f"{self.root}/{view}/axes"

    # diagnostics
    @property
    def diagnostics(self) -> str:
        return f"{self.root}/diagnostics"

    @property
    def level(self) -> str:
        return f"{self.root}/diagnostics/level"

    @property
    def real_time_factor(self) -> str:
        return f"{self.root}/diagnostics/real_time_factor"

    @property
    def diagnostics_log(self) -> str:
        return f"{self.root}/diagnostics/log"


def output_views(paths: EntityPaths | None = None, topics=None) -> list:
    """One container per output topic of the contract (:func:`dea_twin.runtime.layout.output_topics`),
    named after the topic, holding one time-series view per channel, titled with its label
    (name and unit, e.g. ``capacitance [F]``): the channels of a topic differ in scale by
    many orders of magnitude, so each gets its own y axis.

    Parameters
    ----------
    paths : EntityPaths, optional
        Which root to show (default ``/dea``).
    topics : iterable of str, optional
        The topic roles to show (default: every output topic); unknown ones are ignored.

    Returns
    -------
    list of rerun.blueprint.Vertical
        In table order; topics without a plotted channel are left out.
    """
    import rerun.blueprint as rrb

    from ..runtime.layout import output_topics

    p = paths or EntityPaths()
    want = None if topics is None else set(topics)
    out = []
    for topic, chans in output_topics().items():
        if want is not None and topic not in want:
            continue
        views = [rrb.TimeSeriesView(origin=f"{p.root}/{c.rerun_path}", name=c.label,
                                    plot_legend=rrb.PlotLegend(visible=False))
                 for c in chans if c.rerun_path is not None]
        if views:
            out.append(rrb.Vertical(*views, name=topic))
    return out


def default_blueprint(paths: EntityPaths | None = None, *, with_stresses: bool = True,
                      outputs=None):
    """The default layout: time series left, the 2-D views in the middle, diagnostics next,
    and the output topics (:func:`output_views`) in a column of their own on the right.

    Parameters
    ----------
    paths : EntityPaths, optional
        Which root to show (default ``/dea``).
    with_stresses : bool
        Add a time-series view of the stresses.
    outputs : iterable of str, optional
        The output topics to show (default: all of the contract's; ``()``: none).

    Returns
    -------
    rerun.blueprint.Blueprint
    """
    import rerun.blueprint as rrb

    from .axes import visual_bounds

    p = paths or EntityPaths()
    xr, yr = visual_bounds()

    def view2d(origin: str, name: str):
        return rrb.Spatial2DView(origin=origin, name=name,
                                 visual_bounds=rrb.VisualBounds2D(x_range=xr, y_range=yr))

    series = [
        rrb.TimeSeriesView(origin=p.voltage, name="voltage U [V]"),
        rrb.TimeSeriesView(origin=p.stretch, name="stretch λ"),
        rrb.TimeSeriesView(origin=p.stretch_rate, name="stretch rate dλ/dt [1/s]"),
        rrb.TimeSeriesView(origin=f"{p.series}/xi", name="viscous stretches ξ1..ξ3"),
    ]
    if with_stresses:
        series.append(rrb.TimeSeriesView(origin=p.stress, name="stresses [Pa]"))
    columns = [
        rrb.Vertical(*series),
        rrb.Vertical(
            view2d(p.phase, "phase portrait: dλ/dt [1/s] vs stretch λ [–]"),
            view2d(p.hysteresis, "hysteresis: stretch λ [–] vs voltage U [V]"),
        ),
        rrb.Vertical(
            view2d(p.poincare, "stroboscopic, 1 per period: dλ/dt [1/s] vs λ"),
            rrb.TimeSeriesView(origin=p.level, name="diagnostic level (0 OK … 3 STALE)"),
            rrb.TimeSeriesView(origin=p.real_time_factor, name="real-time factor"),
            rrb.TextLogView(origin=p.diagnostics_log, name="diagnostic messages"),
            row_shares=[2.2, 1, 1, 1.2],
        ),
    ]
    shares = [2, 2, 1.5]
    topics = output_views(p, outputs)
    if topics:
        columns.append(rrb.Tabs(*topics, active_tab=0))
        shares.append(2)
    return rrb.Blueprint(rrb.Horizontal(*columns, column_shares=shares), collapse_panels=True)
