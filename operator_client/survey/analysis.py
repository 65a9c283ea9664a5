"""Analysis of survey results: Fig. 10, per-participant thresholds, a psychometric fit.

* :func:`plot_fig10` - the study's Fig. 10: share of Angular / Coarse / Smooth per
  real-world tolerance eps_R and shape (colour = rating, line style = shape), with
  the study's thresholds marked (0.05 mm smooth, 0.25 mm shape only); one panel
  per condition.
* :func:`participant_thresholds` - per participant, shape and condition: the
  **smooth threshold**, the largest tested eps_R at which that eps_R and every
  smaller one were rated Smooth (by majority over repeats), and the **shape-only
  threshold**, the largest eps_R from which down nothing was rated Angular.
  ``None`` where the condition never holds at the smallest eps_R.
* :func:`fit_logistic` - maximum-likelihood logistic fit of P(Smooth) against
  x = log10(eps_R / 1 mm), ``P = 1 / (1 + exp(-(a + b x)))``. Standard errors
  from the inverse Fisher information ``(X^T W X)^-1`` at the estimate, 95 %
  Wald intervals for a and b, and for the 50 % threshold ``x50 = -a / b`` a
  delta-method interval (reported as eps_R in mm). Perfectly separated data
  have no finite estimate; the fit says so instead of returning numbers.
"""

from __future__ import annotations

import csv
import math
from collections import Counter, defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import optimize, stats

from operator_client.survey.design import (
    RATING_LABELS,
    RATINGS,
    SHAPE_ONLY_THRESHOLD_MM,
    SMOOTH_THRESHOLD_MM,
)
from operator_client.survey.results import ResultRow, read_rows

Z95 = float(stats.norm.ppf(0.975))


def load_results(path: str | Path) -> list[ResultRow]:
    """Every answer in ``path`` (see :func:`operator_client.survey.results.read_rows`)."""
    return read_rows(path)


def shares(rows: list[ResultRow]) -> dict[tuple[str, str, float], dict[str, float]]:
    """(condition, shape, eps_R) -> share of each rating (sums to 1)."""
    groups: dict[tuple, Counter] = defaultdict(Counter)
    for r in rows:
        groups[(r.condition, r.shape, r.eps_r_mm)][r.rating] += 1
    return {
        k: {rating: c[rating] / sum(c.values()) for rating in RATINGS} for k, c in groups.items()
    }


def plot_fig10(rows: list[ResultRow], path: str | Path) -> Path:
    """Fig. 10 of the study from any results (see the module docstring)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = shares(rows)
    conditions = sorted({k[0] for k in table}) or ["-"]
    shapes = sorted({k[1] for k in table})
    styles = dict(zip(shapes, ["-", "--", ":", "-."] * 4, strict=False))
    colors = {"angular": "tab:red", "coarse": "tab:orange", "smooth": "tab:green"}
    fig, axes = plt.subplots(
        1, len(conditions), figsize=(6.2 * len(conditions), 4.4), squeeze=False
    )
    participants = len({r.participant for r in rows})
    for ax, cond in zip(axes[0], conditions, strict=True):
        for shape in shapes:
            xs = sorted(k[2] for k in table if k[0] == cond and k[1] == shape)
            for rating in RATINGS:
                ys = [100 * table[(cond, shape, x)][rating] for x in xs]
                ax.plot(xs, ys, styles[shape], color=colors[rating], marker="o", ms=3)
        ax.axvline(SMOOTH_THRESHOLD_MM, color="k", lw=0.8)
        ax.axvline(SHAPE_ONLY_THRESHOLD_MM, color="k", lw=0.8, ls="--")
        for x, label in (
            (SMOOTH_THRESHOLD_MM, "0.05 mm: smooth (study)"),
            (SHAPE_ONLY_THRESHOLD_MM, "0.25 mm: shape only (study)"),
        ):
            ax.text(x, 55, label, fontsize=7, rotation=90, ha="right", va="center")
        ax.set_xscale("log")
        ax.invert_xaxis()
        ax.set_ylim(0, 110)
        ax.set_xlabel("real-world tolerance eps_R (mm)")
        ax.set_ylabel("share of ratings (%)")
        ax.set_title(f"{cond}", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=colors[r], label=RATING_LABELS[r]) for r in RATINGS]
    handles += [Line2D([], [], color="k", ls=styles[s], label=s) for s in shapes]
    axes[0][-1].legend(handles=handles, fontsize=7, loc="center left")
    fig.suptitle(f"Fig. 10: perceived smoothness, n = {participants} participants", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# -- thresholds ----------------------------------------------------------------------


def _majority(ratings: list[str]) -> str:
    """The most frequent rating; a tie goes to the worse one (conservative)."""
    c = Counter(ratings)
    top = max(c.values())
    return next(r for r in RATINGS if c[r] == top)


@dataclass(frozen=True)
class Threshold:
    participant: str
    shape: str
    condition: str
    smooth_mm: float | None  # largest eps_R from which down all is Smooth
    shape_only_mm: float | None  # largest eps_R from which down nothing is Angular
    consistency: float | None  # share of repeated presentations rated the same


def _from_down(levels: list[float], ok: list[bool]) -> float | None:
    """Largest level such that it and every smaller one satisfy ``ok``."""
    best = None
    for level, good in sorted(zip(levels, ok, strict=True)):
        if not good:
            break
        best = level
    return best


def participant_thresholds(rows: list[ResultRow]) -> list[Threshold]:
    """Thresholds per participant, shape and condition (see the module docstring)."""
    groups: dict[tuple, dict[float, list[str]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        groups[(r.participant, r.shape, r.condition)][r.eps_r_mm].append(r.rating)
    out = []
    for (pid, shape, cond), by_level in sorted(groups.items()):
        levels = sorted(by_level)
        maj = [_majority(by_level[x]) for x in levels]
        repeated = [v for v in by_level.values() if len(v) > 1]
        consistency = float(np.mean([len(set(v)) == 1 for v in repeated])) if repeated else None
        out.append(
            Threshold(
                pid,
                shape,
                cond,
                _from_down(levels, [m == "smooth" for m in maj]),
                _from_down(levels, [m != "angular" for m in maj]),
                consistency,
            )
        )
    return out


# -- psychometric fit ------------------------------------------------------------------


@dataclass(frozen=True)
class LogisticFit:
    """P(Smooth) = 1 / (1 + exp(-(a + b log10(eps_R / mm)))) with 95 % intervals."""

    n: int
    smooth: int
    a: float
    b: float
    a_ci: tuple[float, float]
    b_ci: tuple[float, float]
    threshold_mm: float  # eps_R with P(Smooth) = 0.5
    threshold_ci_mm: tuple[float, float]
    covariance: np.ndarray
    converged: bool
    note: str = ""

    def p_smooth(self, eps_r_mm: np.ndarray) -> np.ndarray:
        x = np.log10(np.asarray(eps_r_mm, float))
        return 1.0 / (1.0 + np.exp(-(self.a + self.b * x)))


def _nll(theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    z = theta[0] + theta[1] * x
    # log(1 + e^z) - y z, stable for large |z|
    nll = float(np.sum(np.logaddexp(0.0, z) - y * z))
    p = 1.0 / (1.0 + np.exp(-z))
    grad = np.array([np.sum(p - y), np.sum((p - y) * x)])
    return nll, grad


def fit_logistic(eps_r_mm: np.ndarray, smooth: np.ndarray) -> LogisticFit | None:
    """Fit P(Smooth) against log10(eps_R) (see the module docstring).

    Returns None when the data cannot identify a slope (fewer than two distinct
    eps_R, or all answers the same); a fit whose data are perfectly separated
    comes back with ``converged=False`` and a note.
    """
    x = np.log10(np.asarray(eps_r_mm, dtype=float))
    y = np.asarray(smooth, dtype=float)
    if x.size < 3 or np.unique(x).size < 2 or y.min() == y.max():
        return None
    # separation: every smooth answer at a smaller eps_R than every non-smooth one
    separated = x[y == 1].max() < x[y == 0].min() or x[y == 0].max() < x[y == 1].min()

    if separated:
        # no finite estimate: the step of the data is all that is known, the threshold
        # lies between the two tested levels on either side of it
        smooth_side = x[y == 1]
        other_side = x[y == 0]
        if smooth_side.max() < other_side.min():
            lo, hi = smooth_side.max(), other_side.min()
        else:
            lo, hi = other_side.max(), smooth_side.min()
        nan = math.nan
        return LogisticFit(
            n=int(x.size),
            smooth=int(y.sum()),
            a=nan,
            b=nan,
            a_ci=(nan, nan),
            b_ci=(nan, nan),
            threshold_mm=float(10 ** (0.5 * (lo + hi))),
            threshold_ci_mm=(float(10**lo), float(10**hi)),
            covariance=np.full((2, 2), nan),
            converged=False,
            note="perfectly separated: no finite maximum-likelihood estimate; the threshold "
            "lies between the two tested levels given as its interval",
        )

    def hess(theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        p = 1.0 / (1.0 + np.exp(-(theta[0] + theta[1] * x)))
        w = p * (1 - p)
        return np.array([[w.sum(), (w * x).sum()], [(w * x).sum(), (w * x * x).sum()]])

    res = optimize.minimize(
        _nll,
        np.zeros(2),
        args=(x, y),
        jac=True,
        hess=hess,
        method="trust-exact",
        options={"gtol": 1e-10},
    )
    a, b = (float(v) for v in res.x)
    p = 1.0 / (1.0 + np.exp(-(a + b * x)))
    w = p * (1 - p)
    info = np.array([[w.sum(), (w * x).sum()], [(w * x).sum(), (w * x * x).sum()]])
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        cov = np.full((2, 2), np.inf)
    se_a, se_b = math.sqrt(max(cov[0, 0], 0)), math.sqrt(max(cov[1, 1], 0))
    x50 = -a / b if b != 0 else math.nan
    # delta method: d x50 / d(a, b) = (-1 / b, a / b^2)
    g = np.array([-1.0 / b, a / (b * b)]) if b != 0 else np.array([math.nan, math.nan])
    se_x50 = float(math.sqrt(max(g @ cov @ g, 0)))
    # the score equations hold at the estimate (relative to the sample size)
    stationary = bool(np.max(np.abs(_nll(res.x, x, y)[1])) < 1e-6 * x.size)
    converged = stationary and math.isfinite(se_x50)
    note = "" if converged else "the optimiser did not reach a stationary point"
    return LogisticFit(
        n=int(x.size),
        smooth=int(y.sum()),
        a=a,
        b=b,
        a_ci=(a - Z95 * se_a, a + Z95 * se_a),
        b_ci=(b - Z95 * se_b, b + Z95 * se_b),
        threshold_mm=_pow10(x50),
        threshold_ci_mm=(_pow10(x50 - Z95 * se_x50), _pow10(x50 + Z95 * se_x50)),
        covariance=cov,
        converged=converged,
        note=note,
    )


def _pow10(v: float) -> float:
    with np.errstate(over="ignore"):
        return float(np.power(10.0, v))


def fits_by_group(rows: list[ResultRow]) -> dict[str, LogisticFit | None]:
    """The fit over all answers, per condition and per (shape, condition)."""
    groups: dict[str, list[ResultRow]] = {"all": rows}
    for r in rows:
        groups.setdefault(f"condition={r.condition}", []).append(r)
        groups.setdefault(f"shape={r.shape}, condition={r.condition}", []).append(r)
    return {
        k: fit_logistic(
            np.array([r.eps_r_mm for r in g]), np.array([r.rating == "smooth" for r in g])
        )
        for k, g in groups.items()
    }


def plot_psychometric(rows: list[ResultRow], fits: dict, path: str | Path) -> Path:
    """P(Smooth) per eps_R (points: observed shares) and the fitted curve with its band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = sorted({r.condition for r in rows})
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    rng = np.random.default_rng(0)
    for i, cond in enumerate(conditions):
        color = f"C{i}"
        mine = [r for r in rows if r.condition == cond]
        levels = sorted({r.eps_r_mm for r in mine})
        obs = [np.mean([r.rating == "smooth" for r in mine if r.eps_r_mm == x]) for x in levels]
        ax.plot(levels, obs, "o", color=color, label=f"{cond}: observed")
        fit = fits.get(f"condition={cond}")
        if fit is None:
            continue
        grid = np.logspace(np.log10(min(levels)) - 0.2, np.log10(max(levels)) + 0.2, 200)
        ax.plot(grid, fit.p_smooth(grid), color=color, label=f"{cond}: logistic fit")
        if np.all(np.isfinite(fit.covariance)):
            draws = rng.multivariate_normal([fit.a, fit.b], fit.covariance, size=400)
            z = draws[:, :1] + draws[:, 1:] * np.log10(grid)[None, :]
            curves = 1 / (1 + np.exp(-z))
            lo, hi = np.percentile(curves, [2.5, 97.5], axis=0)
            ax.fill_between(grid, lo, hi, color=color, alpha=0.15, lw=0)
        if fit.converged:
            ax.axvline(fit.threshold_mm, color=color, lw=0.7, ls=":")
    ax.axvline(SMOOTH_THRESHOLD_MM, color="k", lw=0.8)
    ax.axvline(SHAPE_ONLY_THRESHOLD_MM, color="k", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.invert_xaxis()
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("real-world tolerance eps_R (mm)")
    ax.set_ylabel("P(Smooth)")
    ax.set_title("psychometric fit (band: 95 % of parameter draws)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def analyse(path: str | Path, out: str | Path) -> dict:
    """Everything ``mmt survey analyse`` writes: fig10.png, psychometric.png,
    thresholds.csv, fits.csv; returns the numbers (for printing)."""
    rows = load_results(path)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not rows:
        from protocol.errors import UsageError

        raise UsageError(f"results: {path} has no answers yet")
    fits = fits_by_group(rows)
    thresholds = participant_thresholds(rows)
    files = {
        "fig10": plot_fig10(rows, out / "fig10_survey.png"),
        "psychometric": plot_psychometric(rows, fits, out / "psychometric.png"),
    }
    with open(out / "thresholds.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            ["participant", "shape", "condition", "smooth_mm", "shape_only_mm", "consistency"]
        )
        for t in thresholds:
            w.writerow(
                [
                    t.participant,
                    t.shape,
                    t.condition,
                    "" if t.smooth_mm is None else t.smooth_mm,
                    "" if t.shape_only_mm is None else t.shape_only_mm,
                    "" if t.consistency is None else t.consistency,
                ]
            )
    files["thresholds"] = out / "thresholds.csv"
    with open(out / "fits.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(
            [
                "group",
                "n",
                "smooth",
                "a",
                "a_lo",
                "a_hi",
                "b",
                "b_lo",
                "b_hi",
                "threshold_mm",
                "threshold_lo_mm",
                "threshold_hi_mm",
                "converged",
                "note",
            ]
        )
        for k, f in fits.items():
            if f is None:
                w.writerow([k] + [""] * 12 + ["not enough variation to fit"])
                continue
            w.writerow(
                [
                    k,
                    f.n,
                    f.smooth,
                    f.a,
                    *f.a_ci,
                    f.b,
                    *f.b_ci,
                    f.threshold_mm,
                    *f.threshold_ci_mm,
                    f.converged,
                    f.note,
                ]
            )
    files["fits"] = out / "fits.csv"
    return {"rows": rows, "fits": fits, "thresholds": thresholds, "files": files}
