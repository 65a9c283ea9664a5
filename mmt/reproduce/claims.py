"""The reference study's claims, each set next to what a run measured, with a verdict.

:func:`gather_evidence` computes what the rows of a run do not hold (the worst-case
surface for the study's step, control-net maxima against sampled suprema, vertex
and area height distributions); :func:`evaluate` turns rows and evidence into
:class:`Claim` s. Every verdict is a rule on measured numbers, stated in
:data:`RULES` and in the claim's text, so a reader can check it against
``numbers.csv``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mmt.reproduce import evidence
from tessellator import STUDY_SHAPES, derivative_bounds
from tessellator.evaluate import points as surface_points
from tessellator.measure import area_samples

#: Verdicts, from agreeing to not checkable.
HOLDS = "holds"
HOLDS_NOT_GUARANTEED = "holds here, not guaranteed"
NOT_REPRODUCED = "not reproduced"
CONTRADICTED = "contradicted"
NOT_TESTABLE = "not testable by this run"

#: Share of the height range at each end counted as a "pole" band (top and bottom).
POLE_BAND = 0.1
#: Area samples per shape for the height distribution of area.
AREA_SAMPLES = 200_000
#: Tolerance at which the rational-net evidence is measured.
NET_EPS = 0.01

RULES = {
    "error_below_eps": f"{CONTRADICTED} if a paper mesh measures > eps; "
    f"{HOLDS_NOT_GUARANTEED} if none does but the worst-case surface does; else {HOLDS}",
    "error_near_tenth": f"{HOLDS} if the median measured/eps of the paper meshes is in "
    f"[0.05, 0.2]; else {NOT_REPRODUCED}",
    "inverse_proportional": f"{HOLDS} if every paper log-log slope of triangles vs eps "
    f"(eps <= 0.05) is in [-1.15, -0.85]; else {NOT_REPRODUCED}",
    "shape_ratios": f"{HOLDS} if the median triangle ratio to the sphere (paper) is in "
    f"[1.5, 2.5] for hourglass and bullet and the torus lies between the sphere and "
    f"the larger of the two; else {NOT_REPRODUCED}",
    "pole_concentration": f"{HOLDS} if the paper sphere's vertex share in the pole bands "
    f"is >= 1.5x their area share; else {NOT_REPRODUCED}",
    "smooth_at_50um": f"{NOT_TESTABLE} without a survey CSV (perception); with one: "
    f"{HOLDS} if more than half the ratings at eps_R = 0.05 mm are Smooth",
    "table1_mapping": f"{HOLDS} if protocol.units maps 1 model unit to 25 mm",
}


@dataclass
class Claim:
    """One claim of the study: its words, where it says so, what was measured, verdict."""

    key: str
    claim: str
    source: str
    measured: str
    verdict: str
    numbers: dict[str, float] = field(default_factory=dict)
    rule: str = ""

    def __post_init__(self) -> None:
        self.rule = self.rule or RULES.get(self.key, "")


# -- evidence ----------------------------------------------------------------------


def height_distributions(
    run, samples: int = AREA_SAMPLES, seed: int = 0
) -> dict[str, dict[str, np.ndarray]]:
    """Per shape: ``area_z`` (heights of area-uniform surface samples), ``profile`` ((k, 2)
    radius and height along the profile) and each kept method's vertex heights at the
    fig. 9 tolerance."""
    from mmt.reproduce.common import FIG9_EPS, nearest_eps

    e9 = nearest_eps(run.eps, FIG9_EPS)
    rng = np.random.default_rng(seed)
    out = {}
    for shape in run.shapes:
        s = STUDY_SHAPES[shape]()
        u, v, _ = area_samples(s, samples, rng)
        d = {"area_z": surface_points(s, u, v)[:, 2], "eps": np.array(e9)}
        t = np.linspace(*s.domain_u, 2001)
        prof = surface_points(s, t, np.full_like(t, s.domain_v[0]))
        d["profile"] = np.column_stack([np.hypot(prof[:, 0], prof[:, 1]), prof[:, 2]])
        for m in run.methods:
            mesh = run.meshes.get((shape, m, e9))
            if mesh is not None:
                d[m] = mesh.vertices[:, 2]
        out[shape] = d
    return out


def pole_ratio(vertex_z: np.ndarray, area_z: np.ndarray, band: float = POLE_BAND) -> float:
    """(share of vertices in the top and bottom ``band`` of the height range) /
    (share of surface area there): 1 means geometry follows area."""
    lo, hi = float(area_z.min()), float(area_z.max())
    h = band * (hi - lo)

    def share(z: np.ndarray) -> float:
        return float(np.mean((z <= lo + h) | (z >= hi - h)))

    return share(vertex_z) / share(area_z)


def gather_evidence(run, samples: int, tick: Callable[[str], None] | None = None) -> dict:
    """The evidence the claims need beyond the mesh rows (see the module docstring)."""
    tick = tick or (lambda _: None)
    ev: dict[str, Any] = {"numbers": []}
    worst = evidence.paper_step_worst_case()
    ev["worst_case"] = worst
    for m in ("paper", "global"):
        for q in ("triangles", "step", "error_bound", "measured_error"):
            ev["numbers"].append(("worst_case", "quadratic_bowl", m, worst["eps"], q, worst[m][q]))
    ev["numbers"].append(
        (
            "worst_case",
            "quadratic_bowl",
            "",
            worst["eps"],
            "closed_form",
            worst["closed_form_error"],
        )
    )
    tick("worst-case surface")
    nets = {}
    for shape in run.shapes:
        nets[shape] = e = evidence.rational_net_evidence(STUDY_SHAPES[shape](), NET_EPS, samples)
        for i, name in enumerate(("D1", "D2", "D3")):
            ev["numbers"].append(("nets", shape, "sampled", NET_EPS, name, e["sampled"][i]))
            ev["numbers"].append(("nets", shape, "certified", NET_EPS, name, e["certified"][i]))
            for variant in evidence.NET_VARIANTS:
                ev["numbers"].append(
                    ("nets", shape, variant, NET_EPS, name, e[variant]["bounds"][i])
                )
        for variant in evidence.NET_VARIANTS:
            for q in ("sum_ratio", "triangles", "measured_error"):
                ev["numbers"].append(("nets", shape, variant, NET_EPS, q, e[variant][q]))
    ev["nets"] = nets
    tick("control nets")
    lambdas = {}
    for shape in run.shapes:
        b = derivative_bounds(STUDY_SHAPES[shape]())
        lambdas[shape] = b.total
    ev["d_total"] = lambdas
    heights = height_distributions(run)
    ev["heights"] = heights
    for shape, d in heights.items():
        for m in run.methods:
            if m in d:
                r = pole_ratio(d[m], d["area_z"])
                ev["numbers"].append(("fig9", shape, m, float(d["eps"]), "pole_ratio", r))
    tick("height distributions")
    return ev


def survey_evidence(results, path) -> dict:
    """Share of Smooth ratings at each eps_R of a survey results table."""
    smooth = {}
    for eps_r in sorted({r.eps_r_mm for r in results}):
        at = [r for r in results if r.eps_r_mm == eps_r]
        smooth[eps_r] = sum(r.rating == "smooth" for r in at) / len(at)
    return {
        "path": str(path),
        "participants": len({r.participant for r in results}),
        "ratings": len(results),
        "smooth_share": smooth,
    }


# -- claims ------------------------------------------------------------------------


def _rows(run, method: str) -> list[dict]:
    return [r for r in run.rows if r["method"] == method]


def loglog_slope(eps: list[float], triangles: list[float]) -> float:
    """Least-squares slope of log(triangles) against log(eps)."""
    if len(eps) < 2:
        return math.nan
    return float(np.polyfit(np.log(eps), np.log(triangles), 1)[0])


def claim_error_below_eps(run) -> Claim:
    paper = _rows(run, "paper")
    worst = run.evidence.get("worst_case")
    if not paper:
        return Claim(
            "error_below_eps",
            _TEXT["error_below_eps"],
            "§1, §5.1, Fig. 8",
            "no paper meshes",
            NOT_TESTABLE,
        )
    top = max(paper, key=lambda r: r["measured_over_eps"])
    over = [r for r in paper if r["measured_error"] > r["eps"]]
    bound_top = max(paper, key=lambda r: r["error_bound"] / r["eps"])
    nums = {
        "max_measured_over_eps": top["measured_over_eps"],
        "meshes_over_eps": len(over),
        "meshes": len(paper),
        "max_own_bound_over_eps": bound_top["error_bound"] / bound_top["eps"],
    }
    text = (
        f"paper meshes: max measured error {top['measured_over_eps']:.3f} eps "
        f"({top['shape']}, eps {top['eps']:g}); {len(over)} of {len(paper)} above eps. "
        f"The rectangle theorem at the study's step allows up to "
        f"{nums['max_own_bound_over_eps']:.3f} eps on these shapes "
        f"({bound_top['shape']}, eps {bound_top['eps']:g})"
    )
    verdict = HOLDS
    if worst is not None:
        ratio = worst["paper"]["measured_error"] / worst["eps"]
        nums["worst_case_measured_over_eps"] = ratio
        text += (
            f"; on the surface (u, v, u^2 + v^2) the study's step measures "
            f"{ratio:.4f} eps (closed form 9/8 = 1.125)"
        )
        if ratio > 1.0:
            verdict = HOLDS_NOT_GUARANTEED
    if over:
        verdict = CONTRADICTED
    return Claim(
        "error_below_eps", _TEXT["error_below_eps"], "§1, §5.1, Fig. 8", text, verdict, nums
    )


def claim_error_near_tenth(run) -> Claim:
    paper = _rows(run, "paper")
    if not paper:
        return Claim(
            "error_near_tenth",
            _TEXT["error_near_tenth"],
            "§5.1, §7",
            "no paper meshes",
            NOT_TESTABLE,
        )
    ratios = np.array([r["measured_over_eps"] for r in paper])
    med = float(np.median(ratios))
    nums = {"median": med, "min": float(ratios.min()), "max": float(ratios.max())}
    parts = [
        f"paper meshes: measured/eps median {med:.3f} (range {ratios.min():.3f}-{ratios.max():.3f})"
    ]
    for m in run.methods:
        if m != "paper" and _rows(run, m):
            r = np.median([x["measured_over_eps"] for x in _rows(run, m)])
            nums[f"median_{m}"] = float(r)
            parts.append(f"{m} {r:.3f}")
    verdict = HOLDS if 0.05 <= med <= 0.2 else NOT_REPRODUCED
    text = "; ".join(parts)
    if verdict == NOT_REPRODUCED:
        text += (
            ". With exact (certified, tight) derivative bounds the study's step errs by about "
            "half of eps; eps/10 is what loose bounds give (4-D or quotient-rule control-net "
            "bounds, research/tessellation.md §2.4)"
        )
    return Claim("error_near_tenth", _TEXT["error_near_tenth"], "§5.1, §7", text, verdict, nums)


def claim_inverse_proportional(run) -> Claim:
    nums, parts, ok = {}, [], True
    for m in run.methods:
        for shape in run.shapes:
            pts = sorted(
                (r["eps"], r["triangles"])
                for r in run.rows
                if r["shape"] == shape and r["method"] == m and r["eps"] <= 0.05
            )
            if len(pts) < 2:
                continue
            slope = loglog_slope([p[0] for p in pts], [p[1] for p in pts])
            nums[f"slope_{m}_{shape}"] = slope
            if m == "paper":
                parts.append(f"{shape} {slope:.2f}")
                ok &= -1.15 <= slope <= -0.85
    if not parts:
        return Claim(
            "inverse_proportional",
            _TEXT["inverse_proportional"],
            "§5.1, Fig. 7, §7",
            "fewer than two eps <= 0.05 in this run",
            NOT_TESTABLE,
            nums,
        )
    others = [
        f"{m} {np.median([v for k, v in nums.items() if k.startswith(f'slope_{m}_')]):.2f}"
        for m in run.methods
        if m != "paper" and any(k.startswith(f"slope_{m}_") for k in nums)
    ]
    text = "log-log slope of triangles vs eps (eps <= 0.05), paper: " + ", ".join(parts)
    if others:
        text += "; median slope " + ", ".join(others)
    return Claim(
        "inverse_proportional",
        _TEXT["inverse_proportional"],
        "§5.1, Fig. 7, §7",
        text,
        HOLDS if ok else NOT_REPRODUCED,
        nums,
    )


def claim_shape_ratios(run) -> Claim:
    if "sphere" not in run.shapes or len(run.shapes) < 2:
        return Claim(
            "shape_ratios",
            _TEXT["shape_ratios"],
            "§5.1, Fig. 7",
            "needs the sphere and another shape",
            NOT_TESTABLE,
        )
    nums, parts = {}, []
    for m in run.methods:
        for shape in run.shapes:
            if shape == "sphere":
                continue
            ratios = []
            for e in run.eps:
                a, s = run.row(shape, m, e), run.row("sphere", m, e)
                if a and s:
                    ratios.append(a["triangles"] / s["triangles"])
            if ratios:
                nums[f"ratio_{m}_{shape}"] = float(np.median(ratios))
                if m == "paper":
                    parts.append(f"{shape} {np.median(ratios):.2f}x")
    paper = {k.split("_")[-1]: v for k, v in nums.items() if k.startswith("ratio_paper_")}
    ok = all(1.5 <= paper.get(s, 0) <= 2.5 for s in ("hourglass", "bullet") if s in run.shapes)
    if "torus" in paper:
        top = max([paper.get(s, 0) for s in ("hourglass", "bullet")] + [0])
        ok &= 1.0 <= paper["torus"] <= top
    others = [
        f"{m}: "
        + ", ".join(
            f"{k.split('_')[-1]} {v:.2f}x" for k, v in nums.items() if k.startswith(f"ratio_{m}_")
        )
        for m in run.methods
        if m != "paper"
    ]
    text = "median over eps of triangles / sphere's, paper: " + ", ".join(parts)
    if others:
        text += "; " + "; ".join(others)
    text += (
        ". The study's shape definitions are not public (research/tessellation.md §1); "
        "these are tessellator/shapes.py's"
    )
    return Claim(
        "shape_ratios",
        _TEXT["shape_ratios"],
        "§5.1, Fig. 7",
        text,
        HOLDS if ok else NOT_REPRODUCED,
        nums,
    )


def claim_pole_concentration(run) -> Claim:
    nums = {}
    for section, shape, method, _eps, quantity, value in run.evidence.get("numbers", []):
        if section == "fig9" and quantity == "pole_ratio":
            nums[f"pole_ratio_{method}_{shape}"] = value
    if not nums:
        return Claim(
            "pole_concentration",
            _TEXT["pole_concentration"],
            "§5.1, Fig. 9",
            "no height data",
            NOT_TESTABLE,
        )
    e9 = next(iter(run.evidence["heights"].values()))["eps"]
    parts = []
    for m in run.methods:
        vals = [
            f"{k.split('_')[-1]} {v:.2f}"
            for k, v in nums.items()
            if k.startswith(f"pole_ratio_{m}_")
        ]
        if vals:
            parts.append(f"{m}: " + ", ".join(vals))
    text = (
        f"vertex share / area share in the top and bottom {POLE_BAND:.0%} of the height, "
        f"eps {float(e9):g}: " + "; ".join(parts)
    )
    key = "pole_ratio_paper_sphere"
    verdict = NOT_TESTABLE if key not in nums else (HOLDS if nums[key] >= 1.5 else NOT_REPRODUCED)
    return Claim(
        "pole_concentration", _TEXT["pole_concentration"], "§5.1, Fig. 9", text, verdict, nums
    )


def claim_smooth_at_50um(run) -> Claim:
    nums, parts = {}, []
    target = 0.002  # eps_R = 25 mm x 0.002 = 0.05 mm (Table 1)
    at = [r for r in run.rows if math.isclose(r["eps"], target)]
    for r in at:
        if r["method"] == "paper":
            nums[f"measured_mm_{r['shape']}"] = 25.0 * r["measured_error"]
            nums[f"triangles_{r['shape']}"] = r["triangles"]
            parts.append(
                f"{r['shape']} {25e3 * r['measured_error']:.0f} um, {r['triangles']:,} triangles"
            )
    text = (
        "perception is not measured by tessellation. At eps = 0.002 (0.05 mm) the study's "
        "meshes deviate by "
        + (", ".join(parts) if parts else "(eps 0.002 not in this run)")
        + ": its tolerance axis is nominal, the real deviation is smaller. Run `mmt survey`"
    )
    survey = run.evidence.get("survey")
    if survey is None:
        return Claim(
            "smooth_at_50um",
            _TEXT["smooth_at_50um"],
            "Abstract, §5.2, §9",
            text,
            NOT_TESTABLE,
            nums,
        )
    share = next(
        (v for k, v in survey["smooth_share"].items() if math.isclose(k, 0.05, rel_tol=1e-9)),
        None,
    )
    if share is None:
        text += f"; the survey CSV ({survey['path']}) has no ratings at 0.05 mm"
        return Claim(
            "smooth_at_50um",
            _TEXT["smooth_at_50um"],
            "Abstract, §5.2, §9",
            text,
            NOT_TESTABLE,
            nums,
        )
    nums["survey_smooth_share_0.05mm"] = share
    text += (
        f"; survey ({survey['participants']} participants, {survey['ratings']} ratings): "
        f"{share:.0%} Smooth at 0.05 mm"
    )
    return Claim(
        "smooth_at_50um",
        _TEXT["smooth_at_50um"],
        "Abstract, §5.2, §9",
        text,
        HOLDS if share > 0.5 else NOT_REPRODUCED,
        nums,
    )


def claim_table1(run) -> Claim:
    from protocol.units import DEFAULT_MAPPING

    mm = DEFAULT_MAPPING.metres_per_model_unit * 1000.0
    text = (
        f"protocol/units.py: 1 model unit = {mm:g} mm, so eps 0.5 -> {0.5 * mm:g} mm, "
        f"0.002 -> {0.002 * mm:g} mm"
    )
    return Claim(
        "table1_mapping",
        _TEXT["table1_mapping"],
        "§4.2, Table 1",
        text,
        HOLDS if math.isclose(mm, 25.0) else CONTRADICTED,
        {"mm_per_unit": mm},
    )


_TEXT = {
    "error_below_eps": "Meshes have an error less than the tolerance eps; "
    "'the mesh error does not exceed the tolerance at any point'",
    "error_near_tenth": "The maximum error is almost an order of magnitude lower than eps "
    "(about eps/10)",
    "inverse_proportional": "Triangles are roughly inversely proportional to eps "
    "(halving eps doubles them)",
    "shape_ratios": "Hourglass and bullet need about 2x the sphere's triangles; "
    "the torus lies in between",
    "pole_concentration": "Geometry concentrates near the top and bottom (the poles), "
    "out of proportion to their area",
    "smooth_at_50um": "eps = 0.05 mm is felt smooth by a clear majority",
    "table1_mapping": "eps_R = 100 mm / 4 x eps (Table 1)",
}

CLAIMS = (
    claim_error_below_eps,
    claim_error_near_tenth,
    claim_inverse_proportional,
    claim_shape_ratios,
    claim_pole_concentration,
    claim_smooth_at_50um,
    claim_table1,
)


def evaluate(run) -> list[Claim]:
    """Every claim of :data:`CLAIMS` on ``run``."""
    return [c(run) for c in CLAIMS]
