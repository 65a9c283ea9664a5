"""``mmt survey``: the perceived-smoothness survey in a browser; ``mmt survey analyse``."""

from __future__ import annotations

import argparse
import hashlib
import math
import sys
import time
import webbrowser
from pathlib import Path

from protocol.errors import UsageError

DEFAULT_RESULTS = "survey/results.csv"


def _seed_for(participant: str) -> int:
    """A participant's own shuffle seed (reproducible from the id alone)."""
    return int(hashlib.sha256(participant.encode()).hexdigest()[:8], 16)


def _design(args: argparse.Namespace, participant: str):
    from operator_client.survey.design import SurveyDesign

    seed = args.seed if args.seed is not None else _seed_for(participant)
    return SurveyDesign(
        shapes=tuple(args.shapes),
        eps=tuple(args.eps),
        conditions=tuple(args.conditions),
        order=args.order,
        seed=seed,
        repeats=args.repeats,
        method=args.method,
        mm_per_unit=args.mm_per_unit,
    )


def _device(args: argparse.Namespace):
    """The device spec, or a function of the world for the scripted hands."""
    from operator_client.client import script_target
    from operator_client.devices import FalconConfig, FalconEmulatedConfig, SimConfig

    if args.device == "falcon":
        from operator_client.devices.base import DeviceError
        from operator_client.devices.falcon.comm import find_falcons

        try:
            if not find_falcons():
                raise UsageError("--device falcon: no Novint Falcon found; run 'mmt falcon probe'")
        except DeviceError as exc:
            raise UsageError(f"--device falcon: {exc}") from None
        return FalconConfig(firmware=args.firmware)

    def scripted(world):
        t = script_target(world, 0)
        script_args = {k: t[k] for k in ("point", "normal", "direction", "length")}
        if args.device == "sim":
            return SimConfig("strokes", script_args, seed=0)
        return FalconEmulatedConfig(args.firmware, "strokes", script_args, 0)

    return scripted


def cmd_survey(args: argparse.Namespace) -> int:
    if getattr(args, "survey_command", None) == "analyse":
        return cmd_analyse(args)
    from tqdm import tqdm

    from operator_client.loop import LoopConfig
    from operator_client.survey.design import check_participant, new_participant_id
    from operator_client.survey.results import ResultsFile
    from operator_client.survey.runner import prepare_meshes, run_survey
    from operator_client.survey.state import SurveyState
    from operator_client.survey.ui import SurveyUI
    from operator_client.viewer.scene_view import SceneView
    from operator_client.world import Material

    if args.firmware and not args.device.startswith("falcon"):
        raise UsageError("--firmware: only with --device falcon or falcon-emulated")
    if args.firmware and not Path(args.firmware).is_file():
        raise UsageError(f"--firmware: file not found: {args.firmware}")
    if not (math.isfinite(args.stiffness) and 50 <= args.stiffness <= 5000):
        raise UsageError(f"--stiffness: must be in [50, 5000] N/m, got {args.stiffness:g}")
    participant = check_participant(args.participant or new_participant_id())
    design = _design(args, participant)
    results = ResultsFile(args.results)
    if results.dropped_bytes:
        print(
            f"survey: {results.path} ended in a line cut short ({results.dropped_bytes} bytes, "
            "an answer that was never confirmed); removed it",
            file=sys.stderr,
        )
    state = SurveyState(design, participant, results, args.device)
    if not state.remaining:
        print(f"survey: participant {participant} has answered all {state.n_trials} trials")
        return 0
    bar = tqdm(
        total=len(design.shapes) * (len(design.eps) + 1), desc="survey meshes", file=sys.stderr
    )
    meshes = prepare_meshes(design, progress=lambda _: bar.update(1))
    bar.close()
    try:
        loop = LoopConfig(rate_hz=args.rate, realtime=not args.no_realtime)
    except ValueError as exc:
        raise UsageError(f"--rate: {exc}") from None
    view = SceneView(host=args.host, port=args.port, camera_distance_m=0.11, title="mmt survey")
    try:
        ui = SurveyUI(view, participant)
        resumed = f", resuming after {state.resumed} answers" if state.resumed else ""
        print(
            f"survey: open {view.url} (participant {participant}, {state.n_trials} trials"
            f"{resumed}; answers are appended to {results.path})",
            flush=True,
        )
        if args.open_browser:
            webbrowser.open(view.url)
        summary = run_survey(
            state,
            ui,
            meshes,
            _device(args),
            Material(args.stiffness, damping=0.5),
            loop=loop,
        )
        time.sleep(args.linger)  # the end screen stays readable for a moment
    finally:
        view.close()
    print(
        f"survey: {summary['phase']}; {summary['answers']} answers this run, "
        f"{state.answered_total} of {state.n_trials} in {results.path}; haptic loop "
        f"{summary['ticks']} ticks, {summary['missed_deadlines']} missed deadlines"
    )
    return 0


def cmd_analyse(args: argparse.Namespace) -> int:
    from operator_client.survey.analysis import analyse

    out = Path(args.out) if args.out else Path(args.results_csv).with_suffix("")
    if args.out is None:
        out = out.parent / f"{out.name}-analysis"
    result = analyse(args.results_csv, out)
    rows = result["rows"]
    print(
        f"{len(rows)} answers from {len({r.participant for r in rows})} participants "
        f"in {args.results_csv}"
    )
    late = [r for r in rows if r.missed_deadlines > 0.01 * 1000 * max(r.response_s, 1e-3)]
    print(
        f"haptic loop: {len(late)} of {len(rows)} answers were given while more than 1 % of "
        "the loop's deadlines were missed (column missed_deadlines; consider excluding them)"
    )
    print("psychometric fit, P(Smooth) = 1 / (1 + exp(-(a + b log10 eps_R/mm))):")
    print(f"  {'group':<40} {'n':>5} {'eps_R at P=0.5 (95 % CI), mm':>34}  slope b (95 % CI)")
    for group, fit in result["fits"].items():
        if fit is None:
            print(f"  {group:<40} {'':>5} {'not enough variation to fit':>34}")
            continue
        lo, hi = fit.threshold_ci_mm
        thr = f"{fit.threshold_mm:.3g} ({lo:.3g}-{hi:.3g})"
        note = f"  [{fit.note}]" if fit.note else ""
        print(
            f"  {group:<40} {fit.n:>5} {thr:>34}  {fit.b:.2f} "
            f"({fit.b_ci[0]:.2f} to {fit.b_ci[1]:.2f}){note}"
        )
    print("per-participant thresholds (largest eps_R from which down: all Smooth / no Angular):")
    for t in result["thresholds"]:
        sm = "below range" if t.smooth_mm is None else f"{t.smooth_mm:g} mm"
        so = "below range" if t.shape_only_mm is None else f"{t.shape_only_mm:g} mm"
        cons = "" if t.consistency is None else f", repeats agree {t.consistency:.0%}"
        print(f"  {t.participant} {t.shape} {t.condition}: smooth {sm}, shape only {so}{cons}")
    for kind, path in result["files"].items():
        print(f"{kind:>12}: {path}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    from operator_client.survey.design import CONDITIONS, ORDERS, STUDY_EPS, STUDY_SHAPES
    from tessellator import METHODS

    p = sub.add_parser(
        "survey",
        help="the perceived-smoothness survey (browser UI, haptic device); 'analyse' results",
        description="Run the reference study's perceived-smoothness survey: each shape at "
        "each tolerance through the haptic loop, rated Angular / Coarse / Smooth in a "
        "browser page (consent first; answers appended to a CSV at once). "
        "'mmt survey analyse RESULTS.csv' draws Fig. 10 and fits thresholds.",
    )
    p.add_argument(
        "--device",
        choices=("falcon", "falcon-emulated", "sim"),
        default="falcon",
        help="falcon: a Novint Falcon; falcon-emulated / sim: dry runs with a scripted hand",
    )
    p.add_argument("--firmware", metavar="FILE", help="Falcon firmware (see README)")
    p.add_argument(
        "--participant",
        metavar="ID",
        help="anonymous id (letters, digits, - and _; default: a new random one); the same "
        "id with the same options resumes",
    )
    p.add_argument("--results", default=DEFAULT_RESULTS, metavar="CSV", help="answers file")
    p.add_argument("--shapes", nargs="+", default=list(STUDY_SHAPES), metavar="SHAPE")
    p.add_argument("--eps", nargs="+", type=float, default=list(STUDY_EPS), metavar="EPS")
    p.add_argument(
        "--conditions",
        nargs="+",
        choices=CONDITIONS,
        default=["shading-off"],
        help="force shading off (the study) and/or on: each is a condition",
    )
    p.add_argument(
        "--order",
        choices=ORDERS,
        default="study",
        help="study: shapes in order, eps decreasing; blocks: shuffled (shape, condition) "
        "blocks, eps decreasing; random: every trial shuffled",
    )
    p.add_argument("--seed", type=int, help="shuffle seed (default: from the participant id)")
    p.add_argument("--repeats", type=int, default=1, help="presentations of each mesh")
    p.add_argument("--method", choices=METHODS, default="paper", help="felt meshes' method")
    p.add_argument(
        "--mm-per-unit",
        type=float,
        default=25.0,
        help="real-world mm per model unit: eps_R = this x eps (study: 25)",
    )
    p.add_argument("--stiffness", type=float, default=800.0, help="surface stiffness, N/m")
    p.add_argument("--rate", type=float, default=1000.0, help="haptic rate, Hz")
    p.add_argument("--no-realtime", action="store_true", help="no SCHED_FIFO / pinning")
    p.add_argument("--host", default="127.0.0.1", help="address of the web UI")
    p.add_argument("--port", type=int, default=0, help="port of the web UI (0: a free one)")
    p.add_argument("--open-browser", action="store_true", help="open the page in a browser")
    p.add_argument("--linger", type=float, default=3.0, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_survey)
    ssub = p.add_subparsers(dest="survey_command", metavar="analyse", required=False)
    a = ssub.add_parser(
        "analyse",
        help="Fig. 10, per-participant thresholds and a logistic fit from a results CSV",
        description="Fig. 10 (share of Angular / Coarse / Smooth per eps_R and shape, the "
        "study's 0.05 mm and 0.25 mm marked), per-participant thresholds and a logistic "
        "fit of P(Smooth) against log10 eps_R with 95 % confidence intervals.",
    )
    a.add_argument("results_csv", metavar="RESULTS.csv")
    a.add_argument("--out", metavar="DIR", help="output directory (default: RESULTS-analysis/)")
    a.set_defaults(func=cmd_analyse)
