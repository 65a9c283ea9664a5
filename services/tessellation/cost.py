"""CPU cost of a tessellation job, estimated before the job runs (in the worker).

The triangle budget does not bound CPU time: a 2 KB degree-10 patch can take a
minute of proofs. :func:`check_cost` refuses a job whose estimated time is over
``spec.cpu_budget_s`` with an eps that fits, in three steps:

1. **Static upper estimate.** The global grid's triangle count is exact and cheap
   (:func:`tessellator.global_spacing.predicted_cells` from the derivative bounds);
   the adaptive method makes fewer triangles than the grid. Per triangle, the cost
   grows with the control points of a Bezier patch, ``(p+1)(q+1)``; per knot span
   there is a fixed cost. With constants measured as an upper envelope on this
   machine class (:data:`ADAPTIVE_S_PER_TRIANGLE`, :data:`ADAPTIVE_SPAN_S`, ...),
   ``static = T_grid * (p+1)(q+1) * c + spans * (p+1)(q+1) * c_s``.
   A job under the budget by this estimate runs at once (no overhead).
2. **Pilot.** Otherwise (adaptive only) the same job runs at ``F * eps`` with
   ``F = static / (budget / 8)`` (at least 16), under a time limit of half the
   budget: adaptive time is proportional to ``1 / eps`` (triangle count ~ area /
   eps), so ``estimate = F * pilot seconds``; the fixed overheads make this an
   overestimate for small jobs. A pilot over its time limit means no eps up to
   ``F * eps`` fits. Before all this, the knot-span part alone is checked: it does
   not shrink with eps, so over the budget no eps fits (and nothing is piloted).
3. **Refusal.** ``eps_fit = eps * estimate / budget`` (time ~ 1/eps), rounded up to
   two significant digits.

The global and paper methods are estimated from the exact count alone (their
per-triangle cost is small and regular).
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from services.tessellation.jobs import JobError, JobSpec, JobTimeout, time_limit

#: Upper envelope of adaptive seconds per grid triangle per Bezier control point
#: (measured: 30 us per grid triangle for the rational sphere, 77 us for a degree-10 patch).
ADAPTIVE_S_PER_TRIANGLE = 4e-6
#: Grid seconds per triangle per Bezier control point (measured 0.13-0.22 us).
GLOBAL_S_PER_TRIANGLE = 0.4e-6
#: Seconds per knot span per Bezier control point (derivative bounds, row placement,
#: proofs per patch): a 100 x 100 degree-1 net (10^4 spans) took 7.2 s on the grid and
#: 93 s adaptive on the shared 2-core machine at a load of ~9 (so ~8x the idle figures).
GLOBAL_SPAN_S = 40e-6
ADAPTIVE_SPAN_S = 300e-6
#: Smallest pilot factor.
MIN_PILOT_FACTOR = 16.0


def _surface_terms(spec: JobSpec, eps: float) -> tuple[int, float, float]:
    """(grid triangles, triangle weight sum, span weight sum) of the job's surfaces."""
    from tessellator import global_spacing
    from tessellator.bounds import derivative_bounds

    triangles, tri_weight, span_weight = 0, 0.0, 0.0
    for s in spec.surfaces:
        weight = (s.degree_u + 1) * (s.degree_v + 1)
        method = "paper" if spec.method == "paper" else "global"
        cells = 2 * int(global_spacing.predicted_cells(s, eps, method, derivative_bounds(s)))
        spans = (np.unique(s.knots_u).size - 1) * (np.unique(s.knots_v).size - 1)
        triangles += cells
        tri_weight += cells * weight
        span_weight += spans * weight
    return triangles, tri_weight, span_weight


def static_estimate(spec: JobSpec, eps: float | None = None) -> float:
    """Seconds, an upper estimate from the grid count (see the module docstring)."""
    eps = spec.eps if eps is None else eps
    _, tri_weight, span_weight = _surface_terms(spec, eps)
    return _static(spec, tri_weight, span_weight)


def _static(spec: JobSpec, tri_weight: float, span_weight: float) -> float:
    if spec.method == "adaptive":
        return tri_weight * ADAPTIVE_S_PER_TRIANGLE + span_weight * ADAPTIVE_SPAN_S
    return tri_weight * GLOBAL_S_PER_TRIANGLE + span_weight * GLOBAL_SPAN_S


def _round_up(value: float) -> float:
    digits = 10 ** (math.floor(math.log10(value)) - 1)
    return math.ceil(value / digits) * digits


def _refuse(
    spec: JobSpec, estimate: float, eps_fit: float | None, how: str, none_fits: str = ""
) -> JobError:
    budget = float(spec.cpu_budget_s or 0.0)
    fits = (
        f"eps {eps_fit:.2g} fits"
        if eps_fit is not None
        else none_fits or "no eps fits; send fewer control points or knot spans"
    )
    return JobError(
        kind="cost",
        field="eps",
        message=f"eps: {spec.eps:g} needs about {estimate:.3g} s of CPU ({how}), over the "
        f"service's budget of {budget:g} s per job; {fits}",
        limit=budget,
        smallest_eps=eps_fit,
    )


def _pilot_seconds(spec: JobSpec, eps: float, limit: float) -> float | None:
    """Seconds of the adaptive job at ``eps`` (None: over ``limit``)."""
    from tessellator.api import TessellationError, tessellate

    start = time.perf_counter()
    try:
        with time_limit(limit):
            tessellate(
                list(spec.surfaces),
                eps,
                spec.method,
                spec.max_triangles,
                two_sided=spec.two_sided,
                threads=1,
            )
    except JobTimeout:
        return None
    except TessellationError:
        pass  # the real job reports it; the time spent still counts
    return time.perf_counter() - start


def span_weight(spec: JobSpec) -> float:
    """Sum over patches of knot spans x (p+1)(q+1): the eps-independent part of the work."""
    total = 0.0
    for s in spec.surfaces:
        spans = (np.unique(s.knots_u).size - 1) * (np.unique(s.knots_v).size - 1)
        total += spans * (s.degree_u + 1) * (s.degree_v + 1)
    return total


def check_cost(spec: JobSpec) -> JobError | None:
    """A kind 'cost' :class:`JobError` if ``spec`` is estimated over its CPU budget.

    The knot-span part comes first and alone: it does not shrink with a larger eps,
    so over the budget nothing else is computed (nor piloted: a pilot on a million
    spans allocates gigabytes inside single numpy calls no alarm can interrupt).
    """
    budget = spec.cpu_budget_s
    if not budget:
        return None
    per_span = ADAPTIVE_SPAN_S if spec.method == "adaptive" else GLOBAL_SPAN_S
    spans_s = span_weight(spec) * per_span
    if spans_s > budget:
        spans = sum(
            (np.unique(s.knots_u).size - 1) * (np.unique(s.knots_v).size - 1) for s in spec.surfaces
        )
        return _refuse(spec, spans_s, None, f"its {spans:,} knot spans alone, at any eps")
    triangles, tri_weight, span_weight_ = _surface_terms(spec, spec.eps)
    if spec.method != "adaptive" and triangles > spec.max_triangles:
        return None  # the exact triangle budget error comes first (and names its eps)
    static = _static(spec, tri_weight, span_weight_)
    if static <= budget:
        return None
    if spec.method != "adaptive":
        return _refuse(spec, static, _round_up(spec.eps * static / budget), "exact grid count")
    factor = max(MIN_PILOT_FACTOR, static / (budget / 8.0))
    pilot = _pilot_seconds(spec, spec.eps * factor, budget / 2.0)
    if pilot is None:  # over budget / 2 even at factor x eps: larger than that, if any
        return _refuse(
            spec,
            factor * budget / 2.0,
            None,
            f"more than {budget / 2.0:g} s for a pilot at {factor:.3g} x eps",
            f"no eps up to {spec.eps * factor:.2g} fits",
        )
    estimate = pilot * factor
    if estimate <= budget:
        return None
    return _refuse(
        spec, estimate, _round_up(spec.eps * estimate / budget), f"a pilot at {factor:.3g} x eps"
    )


def describe(spec: JobSpec) -> dict[str, Any]:
    """The static estimate's parts (for the benchmark and logs)."""
    triangles, tri_weight, span_weight = _surface_terms(spec, spec.eps)
    return {
        "grid_triangles": triangles,
        "static_seconds": static_estimate(spec),
        "span_weight": span_weight,
        "triangle_weight": tri_weight,
    }
