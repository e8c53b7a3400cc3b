"""Pictures of solved shapes: the paper's Fig. 7 (nodes over the surface) and Figs. 8-11.

- :func:`plot_solution`: the 9 nodes drawn as boxes of w x w x h in the pose
  the joint values give (forward kinematics along the mesh's spanning tree),
  over the wanted surface, with a zoom into one node like Fig. 7(d)-(f).
  Boxes are coloured by their position error |d|; a dot marks each surface
  point ps, a short line the surface normal there.
- :func:`plot_sweep`: per surface kind (sphere, cylinder) the errors dm and am
  against the curvature rho with the "rendered" limits (1 mm, 10 deg), and
  the FO at the largest rendered bowl (rho > 0) and dome (rho < 0) curvature,
  the pictures of Figs. 8-11.
- :func:`plot_table`: the sweeps a table holds (or its first shape).

Frames: the solver's node points are in the base frame; the wanted surface
is evaluated at Rz(yaw) p (docs/kinematics.md), so everything is drawn in
that world frame. The figures are drawn with matplotlib's Agg canvas
directly (no global backend switch; safe in worker threads); matplotlib is
imported only when a picture is drawn (it is an optional extra).

"Rendered" is :func:`fo_firmware_host.kinematics.paper.rendered`: the paper's
error limits and the pose physically there (docs/kinematics.md).
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fo_firmware_host.extras import requires_extra
from fo_firmware_host.kinematics.geometry import DEFAULT_GEOMETRY, Geometry
from fo_firmware_host.kinematics.solution import FloatArray, IKSolution

if TYPE_CHECKING:
    with requires_extra("plot"):
        from matplotlib.figure import Figure

#: The paper's Table 4 maximum curvatures (1/m). We read its "concave" as our
#: bowl (rho > 0: node centres lie on a flatter parallel curve, as the paper
#: argues) and "convex" as our dome (rho < 0).
PAPER_RHO_MAX: dict[str, dict[str, float]] = {
    "sphere": {"bowl": 3.33, "dome": 3.20},
    "cylinder": {"bowl": 25.0, "dome": 16.67},
}
DM_LIMIT_MM = 1.0
AM_LIMIT_DEG = 10.0  # the limits drawn (paper.RENDER_D_MM / RENDER_A_DEG)
_BOX_FACES = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7))


def rendered(sol: IKSolution) -> bool:
    """Errors within the paper's limits and the pose physically there (in the domain, clear)."""
    from fo_firmware_host.kinematics.paper import rendered as _rendered

    return _rendered(sol)


def max_rendered(points: Sequence[tuple[float, IKSolution]], sign: int) -> float | None:
    """Largest |rho| of one sign such that every sweep point from 0 up to it is rendered."""
    side = sorted(((abs(r), s) for r, s in points if r * sign > 0 or r == 0), key=lambda t: t[0])
    best: float | None = None
    for r, sol in side:
        if not rendered(sol):
            break
        best = r
    return best


def node_frames_world(sol: IKSolution, geom: Geometry = DEFAULT_GEOMETRY) -> FloatArray:
    """(9, 4, 4) node poses in the world frame (base frame turned by the yaw)."""
    from fo_firmware_host.kinematics.mesh import design1
    from fo_firmware_host.kinematics.transforms import node_frames, rot

    q = np.vstack([sol.alpha, sol.beta, sol.tau, sol.l])
    frames = node_frames(q, design1(1), geom)
    return np.asarray(rot(2, sol.yaw) @ frames)


def _box(frame: FloatArray, geom: Geometry) -> list[FloatArray]:
    hw, hh = geom.w / 2, geom.h / 2
    local = np.array([[-hw, -hw, -hh], [hw, -hw, -hh], [hw, hw, -hh], [-hw, hw, -hh],
                      [-hw, -hw, hh], [hw, -hw, hh], [hw, hw, hh], [-hw, hw, hh]])
    corners = local @ frame[:3, :3].T + frame[:3, 3]
    return [corners[list(f)] for f in _BOX_FACES]


def _draw_fo(ax: Any, sol: IKSolution, surface: Any, geom: Geometry, *,
             extent: float | None = None, centre: FloatArray | None = None,
             labels: bool = True, err_max_mm: float = 5.0, only: int | None = None) -> None:
    """Surface mesh plus node boxes on a 3D axes (world frame, mm)."""
    with requires_extra("plot"):
        from matplotlib import colormaps
        from matplotlib.colors import Normalize
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    ok = bool(np.all(np.isfinite(sol.alpha)))
    frames = node_frames_world(sol, geom) if ok else None
    span = extent if extent is not None else geom.spacing + geom.w
    cx, cy, cz = (0.0, 0.0, geom.h / 2) if centre is None else centre
    n = 41
    xs, ys = np.meshgrid(np.linspace(cx - span, cx + span, n), np.linspace(cy - span, cy + span, n))
    zs = np.asarray(surface.height(xs, ys), dtype=float)
    ax.plot_surface(xs * 1e3, ys * 1e3, zs * 1e3, color="tab:blue", alpha=0.18,
                    linewidth=0.3, edgecolor="tab:blue", rstride=2, cstride=2, shade=False)
    if frames is not None:
        cmap = colormaps["viridis_r"]
        norm = Normalize(0.0, err_max_mm)
        derr = np.concatenate([[0.0], np.abs(sol.d) * 1e3])
        for i, f in enumerate(frames):
            if only is not None and i != only - 1:
                continue
            faces = [v * 1e3 for v in _box(f, geom)]
            ax.add_collection3d(Poly3DCollection(faces, facecolor=cmap(norm(derr[i])),
                                                 edgecolor="k", linewidth=0.4, alpha=0.85))
            top = (f[:3, 3] + f[:3, 2] * geom.h / 2) * 1e3
            ax.scatter(*top, color="crimson", s=8, depthshade=False)
            nrm = np.asarray(surface.normal(np.array(top[0] / 1e3), np.array(top[1] / 1e3)))
            tip = top + nrm.reshape(3) * geom.h * 0.6e3
            ax.plot(*np.stack([top, tip]).T, color="crimson", linewidth=0.8)
            if labels:
                ax.text(top[0], top[1], top[2] + 2.5, str(i + 1), fontsize=7, ha="center")
    ax.set_xlim((cx - span) * 1e3, (cx + span) * 1e3)
    ax.set_ylim((cy - span) * 1e3, (cy + span) * 1e3)
    finite = zs[np.isfinite(zs)]
    zlo = min(float(finite.min()) if finite.size else cz, cz - geom.h) - geom.h / 2
    zhi = max(float(finite.max()) if finite.size else cz, cz) + geom.h / 2
    half = max(span, (zhi - zlo) / 2)
    zmid = (zlo + zhi) / 2
    ax.set_zlim((zmid - half) * 1e3, (zmid + half) * 1e3)
    ax.set_box_aspect((1, 1, 1))
    ax.set_xlabel("x [mm]", fontsize=7, labelpad=-6)
    ax.set_ylabel("y [mm]", fontsize=7, labelpad=-6)
    ax.set_zlabel("z [mm]", fontsize=7, labelpad=-6)
    ax.tick_params(labelsize=6, pad=-2)
    ax.view_init(elev=24, azim=-60)


def _describe(sol: IKSolution) -> str:
    return (f"F={sol.F:.4g}  Fp={sol.Fp:.3g}  Fo={sol.Fo:.3g}\n"
            f"dm={sol.dm_mm:.3g} mm  am={sol.am_deg:.3g} deg  yaw={math.degrees(sol.yaw):.1f} deg\n"
            f"loop residual {sol.loop_residual_m:.1e} m  ({sol.status})")


def _figure(**kwargs: Any) -> Figure:
    with requires_extra("plot"):
        from matplotlib.figure import Figure

    return Figure(**kwargs)


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    with requires_extra("plot"):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(out, dpi=130)
    return out


def plot_solution(solution: IKSolution, surface: Any, path: str | os.PathLike[str], *,
                  title: str | None = None, zoom_node: int = 8,
                  geom: Geometry = DEFAULT_GEOMETRY) -> Path:
    """Fig. 7: the FO's nodes over the wanted surface, and a zoom into ``zoom_node``; a PNG."""
    with requires_extra("plot"):
        from matplotlib import colormaps

    fig = _figure(figsize=(11, 5.2))
    fig.subplots_adjust(left=0.0, right=0.9, bottom=0.08, top=0.9, wspace=0.05)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    _draw_fo(ax, solution, surface, geom)
    ax.set_title("9 nodes over the wanted surface", fontsize=9)
    zx = fig.add_subplot(1, 2, 2, projection="3d")
    if np.all(np.isfinite(solution.alpha)):
        f = node_frames_world(solution, geom)[zoom_node - 1]
        top = f[:3, 3] + f[:3, 2] * geom.h / 2
        _draw_fo(zx, solution, surface, geom, extent=geom.h, centre=top, labels=False,
                 only=zoom_node)
        i = zoom_node - 2
        zx.set_title(f"node {zoom_node}: d = {solution.d[i] * 1e3:.3g} mm, "
                     f"a = {math.degrees(solution.a[i]):.3g} deg", fontsize=9)
    else:
        zx.set_axis_off()
        zx.text2D(0.5, 0.5, "no solution to draw", ha="center", transform=zx.transAxes)
    desc = surface.describe() if hasattr(surface, "describe") else repr(surface)
    fig.suptitle(title or f"{desc}, ko={solution.ko:g}, kp={solution.kp:g}", fontsize=11)
    fig.text(0.02, 0.02, _describe(solution), fontsize=8, family="monospace", va="bottom")
    sm = colormaps["viridis_r"]
    cbar = fig.colorbar(_mappable(sm, 5.0), ax=[ax, zx], shrink=0.45, pad=0.03, location="right",
                        aspect=25)
    cbar.set_label("|d| [mm]", fontsize=8)
    return _save(fig, path)


def _mappable(cmap: Any, vmax: float) -> Any:
    with requires_extra("plot"):
        from matplotlib.cm import ScalarMappable
        from matplotlib.colors import Normalize

    return ScalarMappable(Normalize(0.0, vmax), cmap)


def plot_sweep(sweeps: Mapping[str, Sequence[tuple[float, IKSolution]]],
               path: str | os.PathLike[str], *, title: str | None = None,
               paper: Mapping[str, Mapping[str, float]] | None = PAPER_RHO_MAX,
               geom: Geometry = DEFAULT_GEOMETRY) -> Path:
    """Figs. 8-11: for each kind ("sphere", "cylinder") a row with dm(rho), am(rho), and the
    FO at the largest rendered bowl and dome; ``sweeps[kind]`` is a list of (rho, solution)."""
    from fo_firmware_host.kinematics.surfaces import Cylinder, Sphere

    kinds = [k for k in ("sphere", "cylinder") if sweeps.get(k)]
    if not kinds:
        raise ValueError("no sphere or cylinder sweep to draw")
    fig = _figure(figsize=(15, 4.2 * len(kinds) + 0.4))
    for row, kind in enumerate(kinds):
        pts = sorted(sweeps[kind], key=lambda t: t[0])
        rho = np.array([r for r, _ in pts])
        dm = np.array([s.dm_mm for _, s in pts])
        am = np.array([s.am_deg for _, s in pts])
        good = np.array([rendered(s) for _, s in pts])
        best = {"bowl": max_rendered(pts, +1), "dome": max_rendered(pts, -1)}
        ref = dict(paper.get(kind, {})) if paper else {}
        for col, (vals, limit, label) in enumerate(
                ((dm, DM_LIMIT_MM, "dm [mm]"), (am, AM_LIMIT_DEG, "am [deg]"))):
            ax = fig.add_subplot(len(kinds), 4, 4 * row + col + 1)
            ax.plot(rho, vals, "-", color="0.6", linewidth=0.8)
            ax.plot(rho[good], vals[good], "o", color="tab:green", ms=4, label="rendered")
            ax.plot(rho[~good], vals[~good], "x", color="tab:red", ms=5, label="not rendered")
            ax.axhline(limit, color="k", linestyle=":", linewidth=0.8)
            for side, sign in (("bowl", 1), ("dome", -1)):
                b = best[side]
                if b is not None:
                    ax.axvline(sign * b, color="tab:green", linewidth=0.8)
                if side in ref:
                    ax.axvline(sign * ref[side], color="tab:purple", linestyle="--",
                               linewidth=0.8, label="paper" if side == "bowl" else None)
            ax.set_xlabel("rho [1/m]  (dome < 0 < bowl)", fontsize=8)
            ax.set_ylabel(label, fontsize=8)
            ax.set_title(f"{kind}: {label.split()[0]} against curvature", fontsize=9)
            ax.tick_params(labelsize=7)
            if col == 0:
                ax.legend(fontsize=7, loc="upper center")
        make = Sphere if kind == "sphere" else Cylinder
        by_rho = dict(pts)
        for col, (side, sign) in enumerate((("bowl", 1), ("dome", -1))):
            ax3 = fig.add_subplot(len(kinds), 4, 4 * row + 3 + col, projection="3d")
            r = best[side]
            if r is None:
                ax3.set_axis_off()
                ax3.text2D(0.5, 0.5, f"no {side} rendered", ha="center", transform=ax3.transAxes)
                continue
            sol = by_rho.get(sign * r, by_rho.get(r))
            assert sol is not None
            _draw_fo(ax3, sol, make(sign * r), geom, labels=False)
            paper_txt = f" (paper {ref[side]:g})" if side in ref else ""
            ax3.set_title(f"{kind} {side}: rho max {r:g} 1/m{paper_txt}\n"
                          f"dm {sol.dm_mm:.2f} mm, am {sol.am_deg:.1f} deg", fontsize=8)
    fig.suptitle(title or "maximum rendered curvature (|d| < 1 mm, a < 10 deg, in the domain, "
                 "bodies clear), like the paper's Figs. 8-11", fontsize=11)
    height = 4.2 * len(kinds) + 0.4
    fig.subplots_adjust(left=0.05, right=0.98, top=1 - 0.85 / height, bottom=0.45 / height,
                        wspace=0.3, hspace=0.35)
    return _save(fig, path)


def plot_table(table: Any, path: str | os.PathLike[str]) -> Path:
    """The curvature sweeps a `tables.Table` holds, else its first shape.

    Per kind, the (ko, kp) with the most sphere/cylinder entries is swept; every
    entry is checked for domain and clearance first (tables do not store them).
    """
    from fo_firmware_host.kinematics.ik import check

    groups: dict[tuple[str, float, float], list[tuple[float, IKSolution]]] = {}
    for e in table:
        if e.shape.kind in ("sphere", "cylinder"):
            key = (e.shape.kind, e.shape.ko, e.shape.kp)
            sol = check(e.solution, e.shape.surface()) if e.ok else e.solution
            groups.setdefault(key, []).append((e.shape.param_dict["rho"], sol))
    sweeps: dict[str, list[tuple[float, IKSolution]]] = {}
    for (kind, _, _), pts in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        if kind not in sweeps and len(pts) >= 2:
            sweeps[kind] = pts
    if sweeps:
        return plot_sweep(sweeps, path)
    if len(table) == 0:
        raise ValueError("the table is empty")
    first = table.entries[0]
    return plot_solution(first.solution, first.shape.surface(), path, title=first.name)
