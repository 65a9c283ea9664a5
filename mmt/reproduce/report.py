"""``report.md`` of a study run: the claims table, the evidence, the run's cost."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmt.reproduce import evidence


def _md_cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _bound_section(run) -> list[str]:
    ev = run.evidence
    lines = ["## Where the study's bound is not rigorous", ""]
    worst = ev.get("worst_case")
    if worst:
        p, g = worst["paper"], worst["global"]
        lines += [
            "### 1. λ used as the grid step allows 9/8·ε",
            "",
            "The study's λ = 3·√(ε/(D1+2D2+D3)) (its eq. 1) bounds the *hypotenuse* of a grid "
            "triangle, and the study says the hypotenuse is λ with legs λ/√2; but its eqs. 5–6 "
            "(n_u = ⌈max u/λ⌉ + 1) make λ the *step*, so the legs are λ and the hypotenuse √2·λ. "
            "The sharp rectangle theorem (`tessellator/global_spacing.py`) gives "
            "(D1h² + 2D2h² + D3h²)/8 = 9/8·ε at h = λ, and it is attained. Evidence: the surface "
            f"S(u, v) = (u, v, c(u² + v²)), c = {worst['curvature']:g}, whose second derivatives "
            "are constant (D1 = D3 = 2c, D2 = 0), on a domain of an odd number of steps so one "
            "cell is centred on the apex:",
            "",
            "| mesh | step | triangles | bound (theorem) | measured (meter) | measured / ε |",
            "|---|---|---|---|---|---|",
            f"| study's step (`paper`), ε = {worst['eps']:g} | {p['step']:.6g} "
            f"(λ = {worst['lambda']:.6g}) | {p['triangles']:,} | {p['error_bound']:.6g} "
            f"| {p['measured_error']:.6g} | **{p['measured_error'] / worst['eps']:.4f}** |",
            f"| certified `global`, ε = {worst['eps']:g} | {g['step']:.6g} | {g['triangles']:,} "
            f"| {g['error_bound']:.6g} | {g['measured_error']:.6g} "
            f"| {g['measured_error'] / worst['eps']:.4f} |",
            "",
            f"Closed form at the apex: c·h²/2 = {worst['closed_form_error']:.6g} = 9/8·ε.",
            "",
        ]
    paper = [r for r in run.rows if r["method"] == "paper" and r.get("step_u")]
    if paper:
        lines += [
            "On the study's shapes the tessellator's `paper` meshes (the study's step with "
            "certified D's) carry their own theorem bound; where it exceeds ε the mesh is not "
            "certified:",
            "",
            "| shape | eps | λ (certified D's) | actual step u, v | hypotenuse | bound / ε "
            "| measured / ε |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in sorted(paper, key=lambda r: (r["shape"], -r["eps"])):
            lam = 3 * np.sqrt(r["eps"] / run.evidence["d_total"][r["shape"]])
            hyp = float(np.hypot(r["step_u"], r["step_v"]))
            lines.append(
                f"| {r['shape']} | {r['eps']:g} | {lam:.4g} | {r['step_u']:.4g}, "
                f"{r['step_v']:.4g} | {hyp:.4g} ({hyp / lam:.2f} λ) "
                f"| {r['error_bound'] / r['eps']:.3f} | {r['measured_over_eps']:.3f} |"
            )
        lines.append("")
    nets = ev.get("nets")
    if nets:
        net_eps = next(iter(nets.values()))["eps"]
        lines += [
            "### 2. Control nets of a rational surface underestimate its derivatives",
            "",
            "The study bounds D1..D3 by the control nets of the derivative surfaces (its §3.2, "
            "after Piegl & Richard). Those nets exist for the polynomial numerator "
            "(w·x, w·y, w·z, w), not for S = A/w. Below: maxima over the derivative nets of each "
            "Bézier patch (`homogeneous`: the w·P part; `weights ignored`: P as if not "
            "rational), the suprema sampled on an 801 × 801 grid of exact rational derivatives "
            "(a *lower* estimate of the true suprema), and the tessellator's certified bounds. "
            "**Bold**: a net value below the sampled supremum, i.e. not a bound. The second "
            f"table: the study's grid at ε = {net_eps:g} built with those net values, measured.",
            "",
            "| shape | D | homogeneous net | weights ignored | sampled sup | certified |",
            "|---|---|---|---|---|---|",
        ]
        for shape, e in nets.items():
            for i, name in enumerate(("D1 = sup|S_uu|", "D2 = sup|S_uv|", "D3 = sup|S_vv|")):
                cells = []
                for variant in evidence.NET_VARIANTS:
                    v = e[variant]["bounds"][i]
                    cells.append(f"**{v:.2f}**" if e[variant]["under"][i] else f"{v:.2f}")
                lines.append(
                    f"| {shape} | {_md_cell(name)} | {cells[0]} | {cells[1]} "
                    f"| {e['sampled'][i]:.2f} | {e['certified'][i]:.2f} |"
                )
        lines += [
            "",
            "| shape | net | ΣD / sampled ΣD | triangles | measured error / ε |",
            "|---|---|---|---|---|",
        ]
        for shape, e in nets.items():
            for variant in evidence.NET_VARIANTS:
                x = e[variant]
                lines.append(
                    f"| {shape} | {variant} | {x['sum_ratio']:.3f} | {x['triangles']:,} "
                    f"| {x['measured_error'] / e['eps']:.3f} |"
                )
        lines += [
            "",
            "A net maximum below the supremum makes the step larger than the formula intends; "
            "whether a given mesh then exceeds ε depends on how much slack the rest of the bound "
            "has (on these shapes the study's step errs by about ε/2 with exact D's), so the table "
            "shows measured errors, not only the broken premise.",
            "",
        ]
    return lines


def over_bound(run) -> tuple[list[dict], list[dict]]:
    """(certified meshes measured above their certified bound, any mesh measured above eps)."""
    certified = [
        r
        for r in run.rows
        if r["certified"]
        and r["error_bound"] is not None
        and r["measured_error"] > r["error_bound"]
    ]
    return certified, [r for r in run.rows if r["measured_error"] > r["eps"]]


def _guarantee_section(run) -> list[str]:
    broken, over = over_bound(run)
    n_cert = sum(1 for r in run.rows if r["certified"])
    lines = [
        "## The project's own guarantee",
        "",
        f"Certified meshes (`global`, `adaptive`) measured above their certified bound: "
        f"**{len(broken)} of {n_cert}**"
        + (
            " — a contradiction of the tessellator's theorem, see the rows below."
            if broken
            else "."
        ),
        "",
    ]
    if over:
        lines += [
            "Meshes measured above eps (no method but the certified ones promises eps):",
            "",
            "| shape | method | eps | triangles | bound | measured / eps |",
            "|---|---|---|---|---|---|",
        ]
        for r in broken + [r for r in over if r not in broken]:
            bound = "-" if r["error_bound"] is None else f"{r['error_bound']:.3g}"
            lines.append(
                f"| {r['shape']} | {r['method']} | {r['eps']:g} | {r['triangles']:,} | {bound} "
                f"| {r['measured_over_eps']:.3f} |"
            )
        lines.append("")
    return lines


def write_report(run, table, figures: dict, out: Path, command: str, info: dict) -> Path:
    """Write ``out/report.md``."""
    t = run.timing
    lb, la = t.get("load_before", (0, 0, 0)), t.get("load_after", (0, 0, 0))
    lines = [
        "# Reproduction of the reference study (figures 5–9, its claims)",
        "",
        f"Command: `{command}`  ",
        f"Shapes: {', '.join(run.shapes)}; eps: {', '.join(f'{e:g}' for e in run.eps)}; "
        f"methods: {', '.join(run.methods)}  ",
        f"Run: wall {t.get('wall_s', 0):.1f} s, CPU {t.get('cpu_s', 0):.1f} s "
        f"(this process and its {t.get('jobs', 1)} workers) on {t.get('cpus', 1)} CPUs; "
        f"load average before {lb[0]:.2f} / {lb[1]:.2f} / {lb[2]:.2f}, after "
        f"{la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f} (1 / 5 / 15 min)  ",
        "Versions: " + ", ".join(f"{k} {v}" for k, v in info.items()),
        "",
        "Every error is the two-sided Hausdorff estimate of `tessellator.measure` (10,000 "
        "area-uniform samples, as in the study, plus a 200 × 200 grid; mesh vertices, edge "
        "midpoints and centroids projected onto the surface). Every number below is in "
        "`numbers.csv` (long form) and `meshes.csv` (one row per mesh).",
        "",
    ]
    lines += [f"> {n}" for n in run.notes]
    lines += [
        "## The study's claims",
        "",
        "| # | the study says | where | this run measured | verdict |",
        "|---|---|---|---|---|",
    ]
    for i, c in enumerate(table, 1):
        lines.append(
            f"| {i} | {_md_cell(c.claim)} | {c.source} | {_md_cell(c.measured)} | **{c.verdict}** |"
        )
    lines += ["", "Verdict rules:", ""]
    lines += [f"* `{c.key}`: {c.rule}" for c in table]
    lines.append("")
    lines += _guarantee_section(run)
    lines += _bound_section(run)
    lines += ["## Figures", ""]
    for name, path in figures.items():
        lines.append(f"* {name}: `{Path(path).name}`")
    lines += [
        "",
        "## Meshes",
        "",
        "| shape | method | eps | triangles | bound | measured | measured / eps | seconds |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in run.rows:
        bound = "-" if r["error_bound"] is None else f"{r['error_bound']:.3g}"
        lines.append(
            f"| {r['shape']} | {r['method']} | {r['eps']:g} | {r['triangles']:,} | {bound} "
            f"| {r['measured_error']:.3g} | {r['measured_over_eps']:.3f} | {r['seconds']:.3f} |"
        )
    lines.append("")
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
