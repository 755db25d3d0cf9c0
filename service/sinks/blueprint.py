"""The Rerun entity paths pi-observer logs, and the default layout a new user sees (no arranging).

The layout, top to bottom: velocity north | east | down (estimate, autopilot EKF, truth, paper);
the thrust gain | drag and bias weights | ||W|| | output errors (their scales differ); the 3D path |
the paper observer's 108 weights and their norm (with the paper observer only) | the event log.
"""

from __future__ import annotations

import rerun as rr
import rerun.blueprint as rrb

AXES = ("north", "east", "down")
TIMELINE = "autopilot_time"  # duration, s: the autopilot's clock
WALL_TIMELINE = "wall_time"  # timestamp: the receiver's clock (live runs only)

VELOCITY = {a: f"velocity/{a}" for a in AXES}  # Scalars [estimate, autopilot EKF(, paper observer)]
TRUTH = {a: f"velocity/{a}/truth" for a in AXES}  # Scalars [truth], at the truth's own times
RESIDUAL = "errors/residual"  # Scalars (3) n, e, d
INNOVATION = "errors/innovation"  # Scalars (3) n, e, d
WEIGHTS = "weights/flight"  # Scalars (6), named by observer.flight.WEIGHT_NAMES
W_NORM = "weights/norm/flight"  # Scalars (1) ||W||
PAPER_WEIGHTS = "weights/paper"  # Scalars (108), only with the paper observer
PAPER_W_NORM = "weights/norm/paper"  # Scalars (1)
PATH = "path"  # ViewCoordinates FRD (= NED): north forward, east right, down down
PATH_MEASURED = "path/measured"  # LineStrips3D: a segment of measured positions every few steps
PATH_MODEL = "path/model"  # LineStrips3D: the observer model's positions, same segments
EVENTS = "events"  # TextLog


def _whole_run() -> rrb.VisibleTimeRange:
    """Everything up to the time cursor: the 3D path grows as the run plays."""
    return rrb.VisibleTimeRange(TIMELINE, start=rrb.TimeRangeBoundary.infinite(),
                                end=rrb.TimeRangeBoundary.cursor_relative())


def _some_weights(name: str, shown: list[bool]) -> rrb.TimeSeriesView:
    """A view of the flight weights with only ``shown`` series visible (their scales differ)."""
    return rrb.TimeSeriesView(origin=WEIGHTS, name=name, plot_legend=rrb.PlotLegend(corner="LeftTop"),
                              overrides={WEIGHTS: rr.SeriesLines(visible_series=shown)})


def default_blueprint(paper: bool = False) -> rrb.Blueprint:
    """A grid of every view, named for a reader who has never seen the project."""
    legend = rrb.PlotLegend(corner="LeftTop")
    velocity = [rrb.TimeSeriesView(origin=VELOCITY[a], name=f"Velocity {a} (m/s)", plot_legend=legend) for a in AXES]
    gain = _some_weights("Weight: thrust gain", [True] + [False] * 5)
    drag = _some_weights("Weights: drag and bias", [False] + [True] * 5)
    norm = rrb.TimeSeriesView(origin=W_NORM, name="Convergence ||W||", plot_legend=rrb.PlotLegend(corner="RightBottom"))
    errors = rrb.TimeSeriesView(origin="errors", name="Output errors (m)", plot_legend=legend)
    path = rrb.Spatial3DView(origin=PATH, name="Path NED: measured (orange), model (blue)", time_ranges=_whole_run())
    bottom = [path]
    if paper:
        bottom.append(rrb.TimeSeriesView(origin=PAPER_WEIGHTS, contents=["$origin/**", f"{PAPER_W_NORM}/**"],
                                         name="Paper observer: 108 weights and ||W||",
                                         plot_legend=rrb.PlotLegend(visible=False)))
    bottom.append(rrb.TextLogView(origin=EVENTS, name="Events"))
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(*velocity), rrb.Horizontal(gain, drag, norm, errors), rrb.Horizontal(*bottom),
                     row_shares=[3, 3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline=TIMELINE, play_state="following"),
    )
