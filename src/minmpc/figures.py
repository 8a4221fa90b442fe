"""The paper's figures from loaded runs: Fig 3 (:func:`fig_trajectories`), Fig 4 (:func:`fig_inputs`),
Fig 5 (:func:`fig_distance_lambda`), Fig 6 (:func:`fig_rotor_speeds`) and the pilot trend
(:func:`fig_trend`); :mod:`minmpc.report` describes each and writes them.  Plain matplotlib Figures on an
Agg canvas: no pyplot, no global backend, no display.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch, PathPatch, Rectangle
from matplotlib.path import Path as MplPath
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from minmpc.model import QuadrotorParams
from minmpc.sim.world import Box, Cylinder, Obstacle


from minmpc.rundata import RunData

__all__ = ["fig_distance_lambda", "fig_inputs", "fig_rotor_speeds", "fig_trajectories", "fig_trend",
           "has_trend", "trend_metrics"]

# Novice blue, experienced red as in the paper's Fig 3, then the usual cycle.
_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink",
           "tab:gray", "tab:olive", "tab:cyan")
_OBSTACLE_COLOR = "#8e44ad"
_DPI = 120  # (the PNGs' resolution, dots per inch: minmpc.report saves at it)


def _color(i: int) -> str:
    return _COLORS[i % len(_COLORS)]


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)  # attach an Agg canvas: no pyplot, no global backend
    return fig


# ----------------------------------------------------------------------------- Fig 3


@dataclass(frozen=True)
class _Scene:
    """What Fig 3 draws around the trajectories: reference (m, 3), start and goal (3,), obstacles, r (m)."""

    reference_m: np.ndarray
    start_m: np.ndarray
    goal_m: np.ndarray
    obstacles: tuple[Obstacle, ...]
    tube_radius_m: float


def _scenes(runs: Sequence[RunData]) -> list[_Scene]:
    """One scene per distinct (world, reference, duration, r); the logged reference for unresolved runs."""
    scenes: list[_Scene] = []
    seen: list[tuple] = []
    for r in runs:
        sc = r.scenario
        if sc is None:
            # unresolved: the reference as flown, ending where the log ends
            scenes.append(_Scene(np.asarray(r.ref_pos_m), np.asarray(r.pos_m[0]), np.asarray(r.ref_pos_m[-1]), (),
                                 r.tube_radius_m))
            continue
        key = (sc.world, sc.reference, sc.duration_s, r.tube_radius_m)
        if key in seen:
            continue
        seen.append(key)
        # the planned reference over the whole scenario, also for a run cut short with --steps
        n = max(2, int(math.ceil(sc.duration_s / 0.02)) + 1)
        t = np.linspace(0.0, sc.duration_s, n)
        scenes.append(_Scene(sc.reference.position_m(t), np.asarray(sc.start_pos_m, float),
                             sc.reference.position_m(sc.duration_s), sc.world.obstacles, r.tube_radius_m))
    return scenes


def _cylinder_faces(c: Cylinder, n: int = 32) -> list[np.ndarray]:
    a = np.linspace(0.0, 2.0 * math.pi, n + 1)
    x = c.center_xy_m[0] + c.radius_m * np.cos(a)
    y = c.center_xy_m[1] + c.radius_m * np.sin(a)
    faces = [np.array([[x[i], y[i], c.z_min_m], [x[i + 1], y[i + 1], c.z_min_m],
                       [x[i + 1], y[i + 1], c.z_max_m], [x[i], y[i], c.z_max_m]]) for i in range(n)]
    for z in (c.z_min_m, c.z_max_m):
        faces.append(np.column_stack([x[:-1], y[:-1], np.full(n, z)]))
    return faces


def _box_faces(b: Box) -> list[np.ndarray]:
    (x0, y0, z0), (x1, y1, z1) = b.min_m, b.max_m
    v = np.array([[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
                  [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]])
    quads = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (0, 3, 7, 4))
    return [v[list(q)] for q in quads]


def _obstacle_bounds(ob: Obstacle) -> np.ndarray:
    """Axis-aligned bounds (2, 3): min row, max row, m."""
    if isinstance(ob, Cylinder):
        cx, cy = ob.center_xy_m
        return np.array([[cx - ob.radius_m, cy - ob.radius_m, ob.z_min_m],
                         [cx + ob.radius_m, cy + ob.radius_m, ob.z_max_m]])
    return np.array([ob.min_m, ob.max_m])


def _tube_surface(path_m: np.ndarray, radius_m: float, n_around: int = 20,
                  max_rings: int = 150) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tube of ``radius_m`` around the polyline ``path_m`` (m, 3): X, Y, Z of shape (rings, n_around + 1)."""
    p = np.asarray(path_m, float)
    if len(p) > max_rings:
        p = p[np.unique(np.linspace(0, len(p) - 1, max_rings).astype(int))]
    tangent = np.gradient(p, axis=0) if len(p) > 1 else np.array([[1.0, 0.0, 0.0]])
    norm = np.linalg.norm(tangent, axis=1)
    # Where the path stands still (a hover reference) carry the last direction on.
    last = np.array([1.0, 0.0, 0.0])
    for i in range(len(tangent)):
        if norm[i] > 1e-12:
            last = tangent[i] / norm[i]
        tangent[i] = last
    up = np.array([0.0, 0.0, 1.0])
    n1 = np.cross(tangent, up)
    vertical = np.linalg.norm(n1, axis=1) < 1e-9
    n1[vertical] = np.cross(tangent[vertical], np.array([1.0, 0.0, 0.0]))
    n1 /= np.linalg.norm(n1, axis=1, keepdims=True)
    n2 = np.cross(tangent, n1)
    a = np.linspace(0.0, 2.0 * math.pi, n_around + 1)
    ring = np.cos(a)[None, :, None] * n1[:, None, :] + np.sin(a)[None, :, None] * n2[:, None, :]
    pts = p[:, None, :] + radius_m * ring
    return pts[..., 0], pts[..., 1], pts[..., 2]


def _band_path_xy(path_m: np.ndarray, radius_m: float, n_arc: int = 12, max_points: int = 300) -> MplPath:
    """The x-y footprint of tube B: every point within ``radius_m`` (m) of the path's x-y projection.

    ``path_m`` (m, >= 2 or 3 columns; only x, y used).  Built as one compound path
    of counter-clockwise capsules, one per segment (a disc for a point): under
    matplotlib's non-zero fill rule their union fills once, so a path that laps
    itself (a helix seen from above) or turns tighter than r leaves no holes,
    which offset curves would not guarantee.
    """
    p = np.asarray(path_m, float)[:, :2]
    if len(p) > max_points:
        p = p[np.unique(np.linspace(0, len(p) - 1, max_points).astype(int))]
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
    p = p[keep]  # a vertical or hovering stretch projects to one point: no zero-length segments
    half = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n_arc + 1)
    verts, codes = [], []

    def ring(pts: np.ndarray) -> None:
        verts.extend(pts)
        verts.append(pts[0])
        codes.extend([MplPath.MOVETO] + [MplPath.LINETO] * (len(pts) - 1) + [MplPath.CLOSEPOLY])

    if len(p) == 1:
        a = np.linspace(0.0, 2.0 * math.pi, 2 * n_arc, endpoint=False)
        ring(p[0] + radius_m * np.column_stack([np.cos(a), np.sin(a)]))
    for p0, p1 in zip(p[:-1], p[1:]):
        phi = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
        a1 = phi + half            # cap around the end point, right side to left side
        a0 = phi + math.pi + half  # cap around the start point, left side back to right side
        ring(np.vstack([p1 + radius_m * np.column_stack([np.cos(a1), np.sin(a1)]),
                        p0 + radius_m * np.column_stack([np.cos(a0), np.sin(a0)])]))
    return MplPath(np.array(verts), codes)


def _footprint_patch(ob: Obstacle, **kw: Any) -> Patch:
    """An obstacle's x-y footprint: a Circle for a cylinder, a Rectangle for a box (m)."""
    if isinstance(ob, Cylinder):
        return Circle(ob.center_xy_m, ob.radius_m, **kw)
    (x0, y0, _), (x1, y1, _) = ob.min_m, ob.max_m
    return Rectangle((x0, y0), x1 - x0, y1 - y0, **kw)


def _z_range_m(ob: Obstacle) -> tuple[float, float]:
    if isinstance(ob, Cylinder):
        return ob.z_min_m, ob.z_max_m
    return ob.min_m[2], ob.max_m[2]


def _draw_paths(ax, axp, runs: Sequence[RunData]) -> tuple[list[Any], list[np.ndarray]]:
    """Fig 3's paths, in 3-D (``ax``) and plan view (``axp``), with a cross where a run collided; returns
    the legend handles and the points the axes must show."""
    points = []
    handles: list[Any] = []
    for i, r in enumerate(runs):
        (line,) = ax.plot(r.pos_m[:, 0], r.pos_m[:, 1], r.pos_m[:, 2], color=_color(i), lw=1.6,
                          label=r.label, gid=f"trajectory:{i}", zorder=4)
        axp.plot(r.pos_m[:, 0], r.pos_m[:, 1], color=_color(i), lw=1.4, gid=f"trajectory-xy:{i}", zorder=4)
        handles.append(line)
        points.append(r.pos_m)
        hit = np.flatnonzero(r.collided)
        if hit.size:
            k = hit[0]
            ax.scatter([r.pos_m[k, 0]], [r.pos_m[k, 1]], [r.pos_m[k, 2]], marker="x", s=80, color=_color(i),
                       gid=f"collision:{i}", zorder=5)
            axp.plot([r.pos_m[k, 0]], [r.pos_m[k, 1]], "x", ms=10, mew=2, color=_color(i), gid=f"collision-xy:{i}",
                     zorder=5)
    return handles, points


def fig_trajectories(runs: Sequence[RunData], *, draw_tube: bool = True) -> Figure:
    """Fig 3: trajectories of ``runs`` in {I} (z up, m): a 3-D view and an x-y plan view.

    Left (``fig.axes[0]``), 3-D: the paths, the reference dashed, tube B, the
    start, the goal and the obstacles.  Right (``fig.axes[1]``), the plan view
    from above, equal aspect: the same paths and reference in x-y, tube B's
    footprint (the reference's x-y projection widened by r), the obstacles'
    footprints (cylinders as circles, boxes as rectangles; hatched and labelled
    with their z range when they lie wholly above or below the reference, e.g. an
    overhead beam the path passes under), the start and the goal.  In 3-D alone a
    gentle climb on an axis scaled for the obstacles reads as a flat ring.

    Artist gids, 3-D: ``trajectory:i`` (run i's Line3D, data = ``pos_m``),
    ``reference:j``, ``start:j``, ``goal:j``, ``tube:j`` (scene j: one per distinct
    scenario world/reference), ``obstacle:j:k`` (one Poly3DCollection per obstacle
    k of scene j), ``collision:i`` (a cross where run i collided).  Plan view: the
    same names with ``-xy`` (``trajectory-xy:i``, ``reference-xy:j``,
    ``start-xy:j``, ``goal-xy:j``, ``tube-xy:j`` a PathPatch, ``obstacle-xy:j:k`` a
    Circle or Rectangle, ``collision-xy:i``), and ``unresolved`` (a note) when some
    run's scenario was not found, so that a figure without obstacles says why.
    """
    fig = _new_figure(14.0, 7.0)
    gs = fig.add_gridspec(1, 2, width_ratios=(1.15, 1.0))
    ax = fig.add_subplot(gs[0], projection="3d")
    axp = fig.add_subplot(gs[1])
    # mplot3d sorts artists by depth per artist, not per pixel, so a tall obstacle
    # would hide the path passing in front of it: draw in a fixed order instead,
    # obstacles at the back, then the tube, the reference, the paths and the goal.
    ax.computed_zorder = False
    handles, points = _draw_paths(ax, axp, runs)
    any_obstacles = False
    any_hatched = False
    tube_radii = []
    scenes = _scenes(runs)
    for j, s in enumerate(scenes):
        ref = s.reference_m
        (ref_line,) = ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], "k--", lw=1.0, gid=f"reference:{j}", zorder=3,
                              label="reference" if j == 0 else "_nolegend_")
        axp.plot(ref[:, 0], ref[:, 1], "k--", lw=1.0, gid=f"reference-xy:{j}", zorder=3)
        if j == 0:
            handles.append(ref_line)
        start = ax.scatter([s.start_m[0]], [s.start_m[1]], [s.start_m[2]], marker="o", s=70, color="limegreen",
                           edgecolors="k", depthshade=False, gid=f"start:{j}", zorder=6,
                           label="start" if j == 0 else "_nolegend_")
        goal = ax.scatter([s.goal_m[0]], [s.goal_m[1]], [s.goal_m[2]], marker="*", s=220, color="gold",
                          edgecolors="k", depthshade=False, gid=f"goal:{j}", zorder=6,
                          label="goal" if j == 0 else "_nolegend_")
        axp.plot([s.start_m[0]], [s.start_m[1]], "o", ms=8, color="limegreen", mec="k", gid=f"start-xy:{j}",
                 zorder=6)
        axp.plot([s.goal_m[0]], [s.goal_m[1]], "*", ms=15, color="gold", mec="k", gid=f"goal-xy:{j}", zorder=6)
        if j == 0:
            handles += [start, goal]
        points += [ref, s.start_m[None, :]]
        if draw_tube and s.tube_radius_m > 0:
            X, Y, Z = _tube_surface(ref, s.tube_radius_m)
            ax.plot_surface(X, Y, Z, color="0.5", alpha=0.12, linewidth=0, shade=False, gid=f"tube:{j}",
                            zorder=2)
            band = _band_path_xy(ref, s.tube_radius_m)
            axp.add_patch(PathPatch(band, facecolor="0.5", alpha=0.25, edgecolor="none", gid=f"tube-xy:{j}",
                                    zorder=2))
            points.append(np.column_stack([band.vertices, np.full(len(band.vertices), ref[0, 2])]))
            tube_radii.append(s.tube_radius_m)
        z_lo, z_hi = float(ref[:, 2].min()), float(ref[:, 2].max())
        for k, ob in enumerate(s.obstacles):
            faces = _cylinder_faces(ob) if isinstance(ob, Cylinder) else _box_faces(ob)
            pc = Poly3DCollection(faces, facecolor=_OBSTACLE_COLOR, edgecolor="none", alpha=0.3,
                                  gid=f"obstacle:{j}:{k}", zorder=1)
            ax.add_collection3d(pc)
            ob_lo, ob_hi = _z_range_m(ob)
            # An obstacle wholly above or below the reference (an overhead beam) is one the
            # path passes under or over: hatch its footprint and give its height, else
            # the plan view would show the path running through it.
            apart = ob_lo > z_hi or ob_hi < z_lo
            patch = _footprint_patch(ob, facecolor=_OBSTACLE_COLOR, alpha=0.2 if apart else 0.45,
                                     edgecolor=_OBSTACLE_COLOR, hatch="///" if apart else None,
                                     gid=f"obstacle-xy:{j}:{k}", zorder=1)
            axp.add_patch(patch)
            if apart:
                any_hatched = True
                lo, hi = _obstacle_bounds(ob)
                # at the footprint's bottom edge: its centre is where the path crosses a beam
                axp.text(0.5 * (lo[0] + hi[0]), lo[1] + 0.03, f"z {ob_lo:g}–{ob_hi:g} m", ha="center",
                         va="bottom", fontsize="x-small", color="k", zorder=7, gid=f"obstacle-z:{j}:{k}",
                         bbox=dict(boxstyle="round,pad=0.15", facecolor="white", alpha=0.7, edgecolor="none"))
            points.append(_obstacle_bounds(ob))
            any_obstacles = True
    if tube_radii:
        radii = ", ".join(f"{v:g}" for v in sorted(set(tube_radii)))
        handles.append(Patch(facecolor="0.5", alpha=0.3, label=f"tube B (r = {radii} m)"))
    if any_obstacles:
        handles.append(Patch(facecolor=_OBSTACLE_COLOR, alpha=0.5, label="obstacles"))
    if any_hatched:
        handles.append(Patch(facecolor=_OBSTACLE_COLOR, alpha=0.2, hatch="///", edgecolor=_OBSTACLE_COLOR,
                             label="obstacle above/below the reference"))
    unresolved = [r.label for r in runs if r.scenario is None]
    if unresolved:
        axp.text(0.02, 0.98, f"scenario not found for {', '.join(unresolved)}: obstacles not drawn",
                 transform=axp.transAxes, ha="left", va="top", fontsize="small", color="tab:red", gid="unresolved",
                 wrap=True)
    # Collections added with add_collection3d do not autoscale: set limits from
    # everything drawn, with equal scale on all axes (a helix must look round).
    allp = np.vstack(points)
    lo, hi = allp.min(axis=0) - 0.1, allp.max(axis=0) + 0.1
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(tuple(np.maximum(hi - lo, 1e-3)))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title("Trajectories (frame {I}, z up)")
    ax.legend(handles=handles, loc="upper left", fontsize="small")
    axp.set_xlim(lo[0], hi[0])
    axp.set_ylim(lo[1], hi[1])
    axp.set_aspect("equal")
    axp.set_xlabel("x [m]")
    axp.set_ylabel("y [m]")
    axp.set_title("Plan view (from above)")
    axp.grid(True, alpha=0.3)
    return fig


# ----------------------------------------------------------------------------- Fig 4, 5, 6


def fig_inputs(runs: Sequence[RunData], *, omega_hover_khz: float | None = None) -> Figure:
    """Fig 4: pilot inputs (dashed) vs MI stage-1 commands (solid) over time (s).

    Three rows sharing the time axis: roll φ [deg], pitch θ [deg] (converted with
    ``np.degrees`` from the logged rad) and the mean of the four rotor speeds less
    the hover speed, Ω − Ω_hov [kHz] (the pilot's four are equal: its thrust
    command).  The deviation, not Ω itself, because the commands move by a few
    per cent around hover, and not labelled Ω̄, which is the upper bound in Fig 6.
    ``omega_hover_khz`` defaults to :class:`minmpc.model.QuadrotorParams`'s
    ``omega_hover_khz`` (the log does not record the vehicle parameters).  Line
    gids: ``pilot-roll:i``, ``mi-roll:i``, ``pilot-pitch:i``, ``mi-pitch:i``,
    ``pilot-omega:i``, ``mi-omega:i`` (the last two in kHz from hover).
    """
    hover = QuadrotorParams().omega_hover_khz if omega_hover_khz is None else float(omega_hover_khz)
    fig = _new_figure(9.0, 8.0)
    axes = fig.subplots(3, 1, sharex=True)
    rows = (
        ("roll", r"roll $\varphi$ [deg]", lambda r: np.degrees(r.pilot_roll_rad), lambda r: np.degrees(r.mi_roll_rad)),
        ("pitch", r"pitch $\theta$ [deg]", lambda r: np.degrees(r.pilot_pitch_rad),
         lambda r: np.degrees(r.mi_pitch_rad)),
        ("omega", "mean rotor speed from hover\n" + r"$\Omega - \Omega_\mathrm{hov}$ [kHz]",
         lambda r: r.pilot_omega_khz.mean(axis=1) - hover, lambda r: r.mi_omega_khz.mean(axis=1) - hover),
    )
    for ax, (key, ylabel, pilot_of, mi_of) in zip(axes, rows):
        for i, r in enumerate(runs):
            ax.plot(r.t_s, pilot_of(r), "--", color=_color(i), lw=1.0, alpha=0.8, label=f"{r.label}: pilot",
                    gid=f"pilot-{key}:{i}")
            ax.plot(r.t_s, mi_of(r), "-", color=_color(i), lw=1.4, label=f"{r.label}: MI", gid=f"mi-{key}:{i}")
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
    # Deviations of a few 1e-4 kHz: a common power of ten above the axis instead of 0.00015-style ticks.
    axes[2].ticklabel_format(axis="y", style="sci", scilimits=(-2, 3), useMathText=True)
    axes[2].axhline(0.0, color="k", lw=0.8, gid="omega-hover")
    axes[2].text(0.995, 0.03, rf"$\Omega_\mathrm{{hov}}$ = {hover:.4g} kHz", transform=axes[2].transAxes,
                 ha="right", va="bottom", fontsize="small", gid="omega-hover-label")
    axes[0].legend(loc="upper right", fontsize="small", ncol=max(1, len(runs)))
    axes[0].set_title("Pilot inputs vs mixed-initiative commands")
    axes[-1].set_xlabel("t [s]")
    return fig


def fig_distance_lambda(runs: Sequence[RunData]) -> Figure:
    """Fig 5: left, ``deviation_m`` [m] over t [s] with r dashed; right, λ [-] over t [s].

    Line gids: ``deviation:i`` (data = the logged ``deviation_m``), ``lambda:i``
    (= ``blend.lambda``), ``tube-radius:j`` (horizontal line at each distinct r).
    """
    fig = _new_figure(11.0, 4.2)
    ax_d, ax_l = fig.subplots(1, 2)
    for i, r in enumerate(runs):
        ax_d.plot(r.t_s, r.deviation_m, color=_color(i), lw=1.4, label=r.label, gid=f"deviation:{i}")
        ax_l.plot(r.t_s, r.lam, color=_color(i), lw=1.4, label=r.label, gid=f"lambda:{i}")
    for j, radius in enumerate(sorted({r.tube_radius_m for r in runs})):
        ax_d.axhline(radius, color="k", ls="--", lw=1.0, label=f"r = {radius:g} m", gid=f"tube-radius:{j}")
    ax_d.set_xlabel("t [s]")
    ax_d.set_ylabel(r"distance to reference $\|p - p^r\|$ [m]")
    # Head room above the higher of r and the data, so the legend never sits on the r line.
    top = max([r.tube_radius_m for r in runs] + [float(np.max(r.deviation_m)) for r in runs])
    ax_d.set_ylim(0.0, 1.3 * top if top > 0 else 1.0)
    ax_d.legend(fontsize="small", loc="upper right", ncol=2)
    ax_d.grid(True, alpha=0.3)
    ax_l.set_xlabel("t [s]")
    ax_l.set_ylabel(r"healthiness index $\lambda$ [-]")
    ax_l.set_ylim(0.0, 1.02)
    ax_l.legend(fontsize="small")
    ax_l.grid(True, alpha=0.3)
    return fig


def fig_rotor_speeds(runs: Sequence[RunData], *, params: QuadrotorParams | None = None) -> Figure:
    """Fig 6: per rotor k (one row each), the speed Ω_k [kHz] and the applied torque τ_k [N·m] over t [s].

    Left column: Ω_k with the bounds Ω̲ (``omega_min_khz``) and Ω̄
    (``omega_max_khz``) dashed; right column: τ_k with ±``tau_max_nm`` dashed
    (the input set U of eq 9).  The bounds come from ``params``, by default
    :class:`minmpc.model.QuadrotorParams` (Table II; the log does not record the
    vehicle parameters).  The y axes span the admissible sets, so the figure
    shows how far from its limits each rotor ran.  Line gids: ``omega:i:k``
    (run i, rotor k = 0..3, data = ``omega_khz[:, k]``), ``omega-max:k``,
    ``omega-min:k``, ``tau:i:k`` (data = ``tau_nm[:, k]``), ``tau-max:k``,
    ``tau-min:k``.  ``fig.axes`` is row-major: Ω_1, τ_1, Ω_2, τ_2, ...
    """
    q = QuadrotorParams() if params is None else params
    w_lo, w_hi, tau_max = q.omega_min_khz, q.omega_max_khz, q.tau_max_nm
    fig = _new_figure(11.0, 8.5)
    axes = fig.subplots(4, 2, sharex=True)
    for k in range(4):
        ax_w, ax_t = axes[k]
        for i, r in enumerate(runs):
            ax_w.plot(r.t_s, r.omega_khz[:, k], color=_color(i), lw=1.2, label=r.label, gid=f"omega:{i}:{k}")
            ax_t.plot(r.t_s, r.tau_nm[:, k], color=_color(i), lw=1.2, label=r.label, gid=f"tau:{i}:{k}")
        ax_w.axhline(w_hi, color="k", ls="--", lw=1.0, label=rf"$\bar\Omega$ = {w_hi:g} kHz", gid=f"omega-max:{k}")
        ax_w.axhline(w_lo, color="0.4", ls="--", lw=1.0, label=rf"$\underline{{\Omega}}$ = {w_lo:g} kHz",
                     gid=f"omega-min:{k}")
        ax_t.axhline(tau_max, color="k", ls="--", lw=1.0, label=rf"$\pm\bar\tau$ = ±{tau_max:g} N·m",
                     gid=f"tau-max:{k}")
        ax_t.axhline(-tau_max, color="k", ls="--", lw=1.0, gid=f"tau-min:{k}")
        # a margin of 8 % of the admissible range: bound lines off the frame, room for the legend
        pad_w, pad_t = 0.08 * (w_hi - w_lo), 0.08 * 2.0 * tau_max
        ax_w.set_ylim(w_lo - pad_w, w_hi + pad_w)
        ax_t.set_ylim(-tau_max - pad_t, tau_max + pad_t)
        ax_w.set_ylabel(rf"$\Omega_{k + 1}$ [kHz]")
        ax_t.set_ylabel(rf"$\tau_{k + 1}$ [N·m]")
        for ax in (ax_w, ax_t):
            ax.grid(True, alpha=0.3)
    axes[0, 0].set_title("rotor speeds")
    axes[0, 1].set_title("applied rotor torques")
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize="small", loc="best", ncol=2)
    axes[0, 1].legend(fontsize="small", loc="best", ncol=2)
    return fig


# ----------------------------------------------------------------------------- trend

# Skill metrics the summary's ``skill`` section may carry (see minmpc.summary), in
# drawing order, with axis labels; other numeric keys are drawn after them.
SKILL_METRICS = {
    "time_inside_tube_fraction": "time inside tube [fraction]",
    "lambda_mean": r"mean $\lambda$ [-]",
    "takeover_count": "takeovers [count]",
    "takeover_time_s": "time taken over [s]",
    "takeover_longest_s": "longest takeover [s]",
    "input_smoothness_radps": "attitude input rate RMS [rad/s]",
    "thrust_rate_rms_khzps": "thrust input rate RMS [kHz/s]",
    "tracking_rms_m": "RMS deviation [m]",
    "rms_deviation_m": "RMS deviation [m]",
    "tracking_max_m": "max deviation [m]",
}
# ``skill`` keys that are not per-run measurements worth a trend: the takeover
# threshold is a constant, the time inside the tube in seconds repeats the fraction.
SKILL_IGNORED = frozenset({"takeover_lambda", "time_inside_tube_s"})
# Without a ``skill`` section: summary figures (dotted path into the summary) and labels.
FALLBACK_METRICS = {
    "lambda_mean": r"mean $\lambda$ [-]",
    "max_deviation_m": "max deviation [m]",
    "pilot_metrics.rms_deviation_m": "RMS deviation [m]",
    "fraction_outside_tube": "outside tube [fraction]",
}
_UNIT_SUFFIXES = (("_radps", "rad/s"), ("_khzps", "kHz/s"), ("_mps", "m/s"), ("_khz", "kHz"), ("_rad", "rad"),
                  ("_nm", "N·m"), ("_ms", "ms"), ("_m", "m"), ("_s", "s"), ("_fraction", "fraction"))


def _number(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return None
    return float(v)


def _lookup(summary: Mapping[str, Any], dotted: str) -> float | None:
    v: Any = summary
    for part in dotted.split("."):
        if not isinstance(v, Mapping) or part not in v:
            return None
        v = v[part]
    return _number(v)


def _generic_label(key: str) -> str:
    for suffix, unit in _UNIT_SUFFIXES:
        if key.endswith(suffix):
            return f"{key.removesuffix(suffix).replace('_', ' ')} [{unit}]"
    return f"{key.replace('_', ' ')} [-]"


def trend_metrics(runs: Sequence[RunData]) -> list[tuple[str, str]]:
    """The (summary path, axis label) pairs the trend draws.

    If any run's summary has a ``skill`` section: its numeric keys but
    :data:`SKILL_IGNORED` (known ones in :data:`SKILL_METRICS` order, then others
    sorted), as ``skill.KEY``; otherwise
    :data:`FALLBACK_METRICS`.
    """
    skills = [r.summary.get("skill") for r in runs]
    skills = [s for s in skills if isinstance(s, Mapping)]
    if not skills:
        return list(FALLBACK_METRICS.items())
    keys = {k for s in skills for k, v in s.items() if _number(v) is not None} - SKILL_IGNORED
    known = [k for k in SKILL_METRICS if k in keys]
    other = sorted(keys - set(SKILL_METRICS))
    return [(f"skill.{k}", SKILL_METRICS[k]) for k in known] + [(f"skill.{k}", _generic_label(k)) for k in other]


def _pilot_groups(runs: Sequence[RunData]) -> dict[str, list[int]]:
    groups: dict[str, list[int]] = {}
    for i, r in enumerate(runs):
        groups.setdefault(r.pilot, []).append(i)
    return groups


def has_trend(runs: Sequence[RunData]) -> bool:
    """True if some pilot flew two or more of ``runs`` (then :func:`write_report` draws the trend)."""
    return any(len(ix) >= 2 for ix in _pilot_groups(runs).values())


def fig_trend(runs: Sequence[RunData]) -> Figure:
    """Per-run skill metrics over the run order, one line per pilot (summary ``pilot``).

    x is the run number of that pilot, 1..k, in the order of ``runs`` (the
    command-line order: give flights oldest first).  One panel per metric of
    :func:`trend_metrics`; a metric a run lacks is NaN (a gap).  Line gids:
    ``trend:PATH:PILOT`` (e.g. ``trend:skill.lambda_mean:novice``).
    """
    metrics = trend_metrics(runs)
    groups = _pilot_groups(runs)
    ncol = min(3, len(metrics))
    nrow = int(math.ceil(len(metrics) / ncol))
    fig = _new_figure(4.0 * ncol, 3.2 * nrow)
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, (path, ylabel) in zip(axes, metrics):
        for g, (pilot, idx) in enumerate(groups.items()):
            x = np.arange(1, len(idx) + 1, dtype=float)
            y = np.array([_lookup(runs[i].summary, path) for i in idx], dtype=float)  # None -> nan
            ax.plot(x, y, "o-", color=_color(g), label=pilot, gid=f"trend:{path}:{pilot}")
        ax.set_ylabel(ylabel)
        ax.set_xlabel("run of this pilot [#]")
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.grid(True, alpha=0.3)
    for ax in axes[len(metrics):]:
        ax.set_visible(False)
    axes[0].legend(fontsize="small")
    fig.suptitle("Pilot trend over runs")
    return fig
