"""The study's figures 5-9, drawn offscreen (matplotlib, Agg) from a :class:`StudyRun`.

Each ``figN(run, out) -> path`` writes one PNG into ``out``; :data:`FIGURES` lists
them in order. Figures that compute numbers (the cross-section deviations of
fig. 6) append them to ``run.evidence["numbers"]`` so they land in ``numbers.csv``.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # offscreen: no display needed
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from mpl_toolkits.mplot3d.art3d import Poly3DCollection  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from mmt.bench.tessellate import sphere_lower_bound  # noqa: E402
from tessellator import STUDY_SHAPES, grid_points  # noqa: E402

COLORS = {"paper": "tab:red", "global": "tab:blue", "adaptive": "tab:green", "occ": "tab:purple"}
#: angle of the cutting half-plane for cross-sections: off the v = 0 seam, so no grid
#: line lies in it
SECTION_ANGLE = 0.3


def _method_order(run) -> list[str]:
    return [m for m in ("paper", "global", "adaptive", "occ") if m in run.methods]


def _shaded(ax, vertices: np.ndarray, faces: np.ndarray, color, edges: bool) -> None:
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    light = np.array([0.4, -0.6, 0.7])
    light /= np.linalg.norm(light)
    shade = 0.35 + 0.65 * np.clip(n @ light, 0, 1)
    base = np.array(matplotlib.colors.to_rgb(color))
    fc = np.clip(shade[:, None] * base[None, :], 0, 1)
    coll = Poly3DCollection(
        tri, facecolors=fc, edgecolors="k" if edges else fc, linewidths=0.15 if edges else 0
    )
    ax.add_collection3d(coll)


def _frame3d(ax, lim: float = 1.0, height: float = 1.0) -> None:
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_zlim(-height, height)
    ax.set_box_aspect((lim, lim, height))
    ax.view_init(elev=12, azim=-60)
    ax.set_axis_off()


def fig5(run, out: Path) -> Path:
    """Renders of the hourglass meshes at the study's four eps, and the true surface."""
    from mmt.reproduce.common import FIG5_EPS, figure_eps

    shape = "hourglass" if "hourglass" in run.shapes else run.shapes[0]
    eps = figure_eps(run.eps, FIG5_EPS)[:4]
    methods = [m for m in ("paper", "adaptive") if m in run.methods]
    fig = plt.figure(figsize=(3.0 * (len(eps) + 1), 3.3 * len(methods)))
    s = STUDY_SHAPES[shape]()
    u = np.linspace(*s.domain_u, 160)
    v = np.linspace(*s.domain_v, 160)
    pts = grid_points(s, u, v)
    lim = float(np.abs(pts[..., :2]).max()) * 1.02
    height = float(np.abs(pts[..., 2]).max()) * 1.02
    for row, m in enumerate(methods):
        for col, e in enumerate(eps):
            ax = fig.add_subplot(
                len(methods), len(eps) + 1, row * (len(eps) + 1) + col + 1, projection="3d"
            )
            mesh = run.meshes[(shape, m, e)]
            r = run.row(shape, m, e)
            _shaded(ax, mesh.vertices, mesh.faces, COLORS[m], edges=mesh.triangles <= 4000)
            _frame3d(ax, lim, height)
            title = f"{m}, eps {e:g}\n{mesh.triangles:,} triangles"
            ax.set_title(f"{title}, error {r['measured_over_eps']:.2f} eps", fontsize=8)
        ax = fig.add_subplot(
            len(methods), len(eps) + 1, (row + 1) * (len(eps) + 1), projection="3d"
        )
        ax.plot_surface(
            pts[..., 0],
            pts[..., 1],
            pts[..., 2],
            color="0.7",
            shade=True,
            linewidth=0,
            antialiased=False,
            lightsource=matplotlib.colors.LightSource(azdeg=315, altdeg=45),
        )
        _frame3d(ax, lim, height)
        ax.set_title("true surface (NURBS, 160 x 160 samples)", fontsize=8)
    fig.suptitle(f"Fig. 5: {shape} meshes against the true surface", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "fig5_hourglass_renders.png")


def section(vertices: np.ndarray, faces: np.ndarray, angle: float = SECTION_ANGLE) -> np.ndarray:
    """Segments where the mesh meets the half-plane through the z axis at ``angle``.

    Returns (k, 2, 2) float: per segment two points (radius in the plane, z).
    """
    n = np.array([-math.sin(angle), math.cos(angle), 0.0])
    d = np.array([math.cos(angle), math.sin(angle), 0.0])
    side = vertices @ n
    tri = faces
    s = side[tri]
    segs = []
    for a, b in ((0, 1), (1, 2), (2, 0)):
        cross = (s[:, a] > 0) != (s[:, b] > 0)
        t = np.where(cross, s[:, a] / np.where(cross, s[:, a] - s[:, b], 1.0), 0.0)
        p = vertices[tri[:, a]] + t[:, None] * (vertices[tri[:, b]] - vertices[tri[:, a]])
        segs.append((cross, p))
    hits = (segs[0][0].astype(int) + segs[1][0] + segs[2][0]) == 2
    pts = np.stack([s_[1] for s_ in segs], axis=1)  # (m, 3, 3)
    mask = np.stack([s_[0] for s_ in segs], axis=1)  # (m, 3)
    pts, mask = pts[hits], mask[hits]
    two = pts[mask].reshape(-1, 2, 3)
    radial = two @ d
    # the half-plane: both ends on its side (a pole vertex sits on the axis, radius 0)
    tol = 1e-12 * float(np.abs(vertices).max())
    keep = (radial >= -tol).all(axis=1) & (radial > tol).any(axis=1)
    return np.stack([radial[keep], two[keep][..., 2]], axis=-1)


def profile(shape: str, n: int = 20001) -> np.ndarray:
    """(n, 2) radius and height of the true profile (surface at v = 0)."""
    s = STUDY_SHAPES[shape]()
    t = np.linspace(*s.domain_u, n)
    p = grid_points(s, t, np.array([s.domain_v[0]]))[:, 0]
    return np.column_stack([np.hypot(p[:, 0], p[:, 1]), p[:, 2]])


def fig6(run, out: Path) -> Path:
    """Cross-sections of the hourglass meshes over the true profile, and their distance."""
    shape = "hourglass" if "hourglass" in run.shapes else run.shapes[0]
    true = profile(shape)
    tree = cKDTree(true)
    methods = [m for m in ("paper", "adaptive") if m in run.methods]
    coarse = sorted(run.eps, reverse=True)[:4]
    fig, axes = plt.subplots(1, len(methods) + 1, figsize=(4.6 * (len(methods) + 1), 4.6))
    cmap = plt.get_cmap("viridis")
    for ax, m in zip(axes, methods, strict=False):
        ax.plot(true[:, 0], true[:, 1], "k", lw=1.6, label="true profile")
        for i, e in enumerate(coarse):
            segs = section(run.meshes[(shape, m, e)].vertices, run.meshes[(shape, m, e)].faces)
            lc = LineCollection(
                segs,
                colors=[cmap(i / max(1, len(coarse) - 1))],
                linewidths=1.1,
                linestyles="--",
                label=f"eps {e:g}",
            )
            ax.add_collection(lc)
        ax.set_aspect("equal")
        ax.set_xlabel("radius (model units)")
        ax.set_ylabel("height z")
        ax.set_title(f"{m}: sections at angle {SECTION_ANGLE} rad")
        ax.legend(fontsize=7, loc="lower left")
    ax = axes[-1]
    for m, style in zip(methods, ("-", "--"), strict=False):
        for i, e in enumerate(sorted(run.eps, reverse=True)):
            segs = section(run.meshes[(shape, m, e)].vertices, run.meshes[(shape, m, e)].faces)
            # distance of points along each segment to the true profile
            t = np.linspace(0, 1, 9)[None, :, None]
            along = segs[:, :1] + t * (segs[:, 1:] - segs[:, :1])
            dist, _ = tree.query(along.reshape(-1, 2))
            z = along.reshape(-1, 2)[:, 1]
            order = np.argsort(z)
            c = cmap(i / max(1, len(run.eps) - 1))
            ax.semilogy(
                z[order],
                np.maximum(dist[order], 1e-7),
                style,
                color=c,
                lw=0.6,
                label=f"{m} eps {e:g}" if m == methods[0] or i == 0 else None,
            )
            run.evidence.setdefault("numbers", []).append(
                ("fig6", shape, m, e, "section_max_distance", float(dist.max()))
            )
        ax.set_xlabel("height z")
        ax.set_ylabel("distance to the true profile (model units)")
    ax.set_title("section distance (paper solid, adaptive dashed)")
    ax.legend(fontsize=6, ncol=2)
    fig.suptitle(f"Fig. 6: cross-sections of the {shape} meshes", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "fig6_hourglass_sections.png")


def _per_shape_axes(run, ylabel: str):
    fig, axes = plt.subplots(
        1, len(run.shapes), figsize=(4.1 * len(run.shapes), 3.8), squeeze=False
    )
    for ax, shape in zip(axes[0], run.shapes, strict=True):
        ax.set_title(shape)
        ax.set_xlabel("eps (model units)")
        ax.grid(True, which="both", alpha=0.3)
        ax.invert_xaxis()
    axes[0][0].set_ylabel(ylabel)
    return fig, axes[0]


def fig7(run, out: Path) -> Path:
    """Triangles vs eps per shape and method (log-log), with the sphere's lower bound."""
    fig, axes = _per_shape_axes(run, "triangles")
    eps = np.array(sorted(run.eps))
    for ax, shape in zip(axes, run.shapes, strict=True):
        for m in _method_order(run):
            pts = sorted(
                (r["eps"], r["triangles"])
                for r in run.rows
                if r["shape"] == shape and r["method"] == m
            )
            ax.loglog(*zip(*pts, strict=True), marker="o", ms=3, color=COLORS[m], label=m)
        paper = [r for r in run.rows if r["shape"] == shape and r["method"] == "paper"]
        if paper:
            ref = min(paper, key=lambda r: r["eps"])
            ax.loglog(eps, ref["triangles"] * ref["eps"] / eps, "k:", lw=0.8, label="~ 1/eps")
        if shape == "sphere":
            ax.loglog(
                eps,
                [sphere_lower_bound(e) for e in eps],
                "k--",
                lw=1,
                label="lower bound (inscribed)",
            )
    axes[0].legend(fontsize=7)
    fig.suptitle("Fig. 7: triangles vs eps", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "fig7_triangles.png")


def fig8(run, out: Path) -> Path:
    """Measured two-sided Hausdorff error vs eps per shape and method, with error = eps."""
    fig, axes = _per_shape_axes(run, "measured Hausdorff error (model units)")
    eps = np.array(sorted(run.eps))
    for ax, shape in zip(axes, run.shapes, strict=True):
        ax.loglog(eps, eps, "k-", lw=1, label="error = eps")
        ax.loglog(eps, 9 / 8 * eps, "k--", lw=0.7, label="9/8 eps (study's step, worst case)")
        ax.loglog(eps, eps / 10, "k:", lw=0.7, label="eps / 10 (study's claim)")
        for m in _method_order(run):
            pts = sorted(
                (r["eps"], r["measured_error"])
                for r in run.rows
                if r["shape"] == shape and r["method"] == m
            )
            ax.loglog(*zip(*pts, strict=True), marker="o", ms=3, color=COLORS[m], label=m)
    axes[0].legend(fontsize=6)
    fig.suptitle(
        "Fig. 8: measured error vs eps (two-sided, 10,000 area samples + grid + mesh probes)",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, out / "fig8_error.png")


def fig9(run, out: Path) -> Path:
    """Histograms of vertex height per shape, paper vs adaptive, with the cross-section
    overlaid and the count an area-proportional distribution would give."""
    heights = run.evidence["heights"]
    methods = [m for m in ("paper", "adaptive") if m in run.methods]
    fig, axes = plt.subplots(
        len(methods),
        len(run.shapes),
        figsize=(3.6 * len(run.shapes), 3.4 * len(methods)),
        squeeze=False,
    )
    for col, shape in enumerate(run.shapes):
        d = heights[shape]
        lo, hi = float(d["area_z"].min()), float(d["area_z"].max())
        bins = np.linspace(lo, hi, 31)
        area_share = np.histogram(d["area_z"], bins)[0] / d["area_z"].size
        for row, m in enumerate(methods):
            ax = axes[row][col]
            counts = np.histogram(d[m], bins)[0]
            centres = 0.5 * (bins[1:] + bins[:-1])
            ax.barh(
                centres, counts, height=np.diff(bins), color=COLORS[m], alpha=0.6, label="vertices"
            )
            ax.step(
                area_share * d[m].size,
                bins[1:],
                where="pre",
                color="k",
                lw=0.8,
                label="area-proportional",
            )
            twin = ax.twiny()
            twin.plot(d["profile"][:, 0], d["profile"][:, 1], color="0.3", lw=1.2)
            twin.set_xlim(0, float(d["profile"][:, 0].max()) * 2.2)
            twin.set_xlabel("cross-section radius", fontsize=7)
            twin.tick_params(labelsize=6)
            ax.set_title(f"{shape}, {m}, eps {float(d['eps']):g}", fontsize=8, pad=22)
            ax.set_xlabel("vertices per height bin", fontsize=7)
            ax.set_ylabel("height z", fontsize=7)
            ax.tick_params(labelsize=6)
            if row == 0 and col == 0:
                ax.legend(fontsize=6, loc="center right")
    fig.suptitle("Fig. 9: where the vertices are (bars) vs where the area is (line)", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "fig9_vertex_height.png")


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


FIGURES = {"fig5": fig5, "fig6": fig6, "fig7": fig7, "fig8": fig8, "fig9": fig9}
