"""`mpclab`: run, compare, tune, sweep, bench and serve.

Units at this edge follow the paper: joint angles and the target's angles in degrees,
positions in m. Every bad value exits with status 2 and one line on stderr.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from mpclab.core.controllers import CONTROLLER_NAMES, MPCConfig
from mpclab.core.controllers.config import (
    NMPC_METHODS,
    ORIENTATION_ERRORS,
    QP_SOLVERS,
    RATE_BOUND_READINGS,
)
from mpclab.core.metrics import PAPER_TABLE3
from mpclab.core.plant import PLANT_KINDS
from mpclab.core.simulation import (
    STANDARD_DURATION_S,
    STANDARD_START_DEG,
    STANDARD_TARGET,
    FaultInjection,
    Simulation,
    SimulationConfig,
)

EXIT_USAGE = 2


class UsageError(Exception):
    """A bad value from the user: one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, not usage + traceback
        raise UsageError(message)


def _finite_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"not a finite number: {text!r}")
    return v


def _positive_float(text: str) -> float:
    v = _finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text}")
    return v


def _standard_target_text() -> str:
    t = STANDARD_TARGET
    return " ".join([f"{v:g}" for v in t[:3]] + [f"{math.degrees(v):g}" for v in t[3:]])


def _add_move_args(p: argparse.ArgumentParser, duration_default: float) -> None:
    p.add_argument(
        "--start",
        nargs=6,
        type=_finite_float,
        metavar="Q_DEG",
        help="start joints q1..q6 [deg] (default: the ready pose "
        + " ".join(f"{v:g}" for v in STANDARD_START_DEG)
        + ")",
    )
    p.add_argument(
        "--target",
        nargs=6,
        type=_finite_float,
        metavar="V",
        help="target X Y Z [m] ROLL PITCH YAW [deg] (URDF rpy; default: "
        + _standard_target_text()
        + ")",
    )
    p.add_argument(
        "--duration",
        type=_positive_float,
        default=duration_default,
        help=f"simulated time [s] (default {duration_default:g})",
    )
    p.add_argument(
        "--plant",
        choices=PLANT_KINDS,
        default="dynamic",
        help="dynamic: rigid-body dynamics + joint PID; ideal: joints follow the "
        "commands exactly (default dynamic)",
    )
    p.add_argument(
        "--qp-solver", choices=QP_SOLVERS, default=None, help="QP back end (default daqp)"
    )
    p.add_argument(
        "--nmpc-method",
        choices=NMPC_METHODS,
        default=None,
        help="NMPC: rti (one QP per sample), sqp (converged), ipopt (default rti)",
    )
    p.add_argument(
        "--orientation-error",
        choices=ORIENTATION_ERRORS,
        default=None,
        help="log: rotation-vector error, no singularity (default); rpy: the "
        "paper's roll/pitch/yaw outputs, singular at pitch = +-90 deg",
    )
    p.add_argument("--prediction-horizon", type=int, default=None, help="samples (default 5)")
    p.add_argument("--control-horizon", type=int, default=None, help="samples (default 3)")
    p.add_argument(
        "--rate-bound-reading",
        choices=RATE_BOUND_READINGS,
        default=None,
        help="the MV-rate bound of 10: deg/s per control interval (MATLAB's "
        "meaning, default) or deg/s^2",
    )
    p.add_argument(
        "--mv-rate-limit-deg",
        type=_positive_float,
        default=None,
        help="MV-rate bound, all joints [deg/s per interval, or deg/s^2] (default 10)",
    )
    p.add_argument(
        "--inject-fail-every",
        type=_non_negative_int,
        default=0,
        metavar="N",
        help="fault injection: force a failed solve every Nth step (0: never)",
    )
    p.add_argument(
        "--inject-nan-every",
        type=_non_negative_int,
        default=0,
        metavar="N",
        help="fault injection: a NaN joint measurement every Nth step (0: never)",
    )
    p.add_argument(
        "--preset",
        metavar="FILE|tuned|paper",
        help="start from a preset: a preset file (mpclab tune --out) or a run record, "
        "'tuned' (the shipped tuned preset of the controller) or 'paper' (Tables 1-2, the "
        "default); the flags above override its fields",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mpclab",
        description="MPC Lab: Linear, Adaptive and Nonlinear MPC "
        "of an ABB IRB120 arm over joint-speed PID loops.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="simulate one controller on one move")
    run.add_argument(
        "--controller",
        choices=CONTROLLER_NAMES,
        default=None,
        help="default: the preset file's controller, else ampc",
    )
    _add_move_args(run, STANDARD_DURATION_S)
    run.add_argument("--out", type=Path, help="write the JSON run record here")
    run.add_argument("--csv", type=Path, help="write the samples as CSV here")
    run.add_argument("--html", type=Path, help="write a self-contained HTML report here")

    cmp_ = sub.add_parser("compare", help="the three controllers on the same move (Table 3)")
    _add_move_args(cmp_, STANDARD_DURATION_S)
    cmp_.add_argument(
        "--out-dir",
        type=Path,
        default=Path("runs"),
        help="where the three run records go (default runs/)",
    )
    cmp_.add_argument("--html", type=Path, help="write a self-contained HTML report here")

    _add_tune_parsers(sub)

    bench = sub.add_parser("bench", help="measure the cost of every controller step")
    bench.add_argument("--json", type=Path, help="write the results as JSON here")
    bench.add_argument("--quick", action="store_true", help="fewer steps (for tests)")
    bench.add_argument("--no-dompc", action="store_true", help="skip the do-mpc comparison")

    serve = sub.add_parser("serve", help="serve the dashboard")
    serve.add_argument(
        "--host", default="127.0.0.1", help="bind address (default 127.0.0.1: this machine only)"
    )
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument("--viser-port", type=int, default=8081)
    return parser


def _move(args) -> tuple[np.ndarray, np.ndarray]:
    start = np.radians(args.start) if args.start is not None else np.radians(STANDARD_START_DEG)
    if args.target is not None:
        t = list(args.target)
        target = np.array(t[:3] + [math.radians(v) for v in t[3:]])
    else:
        target = np.array(STANDARD_TARGET)
    return start, target


def _check_move(sim_cfg: SimulationConfig, start: np.ndarray, target: np.ndarray) -> None:
    from mpclab.core.robot import Robot

    robot = Robot()
    lim = robot.limits
    for i in range(6):
        if not lim.lower[i] - 1e-12 <= start[i] <= lim.upper[i] + 1e-12:
            raise UsageError(
                f"--start: q{i + 1} = {math.degrees(start[i]):g} deg is outside the joint range "
                f"[{math.degrees(lim.lower[i]):.2f}, {math.degrees(lim.upper[i]):.2f}] deg"
            )
    lo, hi = sim_cfg.mpc.output_min, sim_cfg.mpc.output_max
    names = ("X", "Y", "Z")
    for i in range(3):
        if not lo[i] <= target[i] <= hi[i]:
            raise UsageError(
                f"--target: {names[i]} = {target[i]:g} m is outside the soft output bounds "
                f"[{lo[i]:g}, {hi[i]:g}] m"
            )


def _preset_mpc(args, controller: str) -> MPCConfig:
    """The preset's configuration (the paper's without --preset). A bad preset raises
    core's ConfigError naming the field: one line, exit 2, before anything runs."""
    if getattr(args, "preset", None) is None:
        return MPCConfig()
    from mpclab.core.presets import load_preset

    return load_preset(args.preset, controller)


def _sim_config(args, controller: str, base: MPCConfig | None = None) -> SimulationConfig:
    base = base if base is not None else _preset_mpc(args, controller)
    flags = {
        "qp_solver": args.qp_solver,
        "nmpc_method": args.nmpc_method,
        "prediction_horizon": args.prediction_horizon,
        "control_horizon": args.control_horizon,
        "rate_bound_reading": args.rate_bound_reading,
        "orientation_error": args.orientation_error,
    }
    if args.mv_rate_limit_deg is not None:
        flags["mv_rate_max"] = (math.radians(args.mv_rate_limit_deg),) * 6
    try:
        mpc = base.replace(**{k: v for k, v in flags.items() if v is not None})
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    faults = FaultInjection(
        fail_every=args.inject_fail_every, nan_state_every=args.inject_nan_every
    )
    return SimulationConfig(controller=controller, plant=args.plant, mpc=mpc, faults=faults)


def _simulate(cfg: SimulationConfig, start, target, duration) -> dict:
    from mpclab.core.report import make_run_record

    sim = Simulation(cfg, start_q=start, target=target)
    sim.run(duration)
    return make_run_record(sim)


def _write(path: Path | None, text: str) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def _channel_line(name: str, m: dict) -> str:
    def f(v, nd=3):
        return "n/a" if v is None else f"{v:.{nd}f}"

    if "rmse_m" in m:
        return (
            f"  {name:<5} rise {f(m['rise_time_s'])} s  overshoot {f(m['overshoot_pct'])} %  "
            f"accuracy {f(m['accuracy_pct'], 2)} %  RMSE {f(m['rmse_m'], 4)} m  "
            f"settling {f(m['settling_time_s'])} s  final error {f(m['final_error_mm'])} mm"
        )
    return (
        f"  {name:<5} rise {f(m['rise_time_s'])} s  overshoot {f(m['overshoot_pct'])} %  "
        f"accuracy {f(m['accuracy_pct'], 2)} %  RMSE {f(m['rmse_rad'], 4)} rad  "
        f"settling {f(m['settling_time_s'])} s  final error {f(m['final_error_deg'])} deg"
    )


def _summary_lines(rec: dict) -> list[str]:
    m = rec["metrics"]
    st = m["solve_time"]
    s = rec["summary"]
    lines = [
        f"{rec['controller'].upper()} on the {rec['plant']} plant, "
        f"{s['duration_s']:g} s simulated in {s['wall_time_s']:.2f} s "
        f"(real-time factor {s.get('real_time_factor', 0):.1f})"
    ]
    lines += [_channel_line(k, v) for k, v in m["channels"].items()]
    lines.append(
        f"  controller step: median {st['median_s'] * 1e6:.1f} us, p99 {st['p99_s'] * 1e6:.1f} us,"
        f" max {st['max_s'] * 1e6:.1f} us, total {st['total_s']:.3f} s, deadline misses "
        f"{st['deadline_misses']}, failed solves {m.get('failed_solves', 0)}, fallbacks "
        f"{m.get('fallbacks', 0)}"
    )
    counts = {k: v for k, v in m.get("status_counts", {}).items() if k != "solved"}
    if counts:
        lines.append(
            "  solver statuses other than solved: "
            + ", ".join(f"{k} x{v}" for k, v in sorted(counts.items()))
        )
    lines.append(
        f"  limits: MV bounds respected {s['mv_bounds_respected']}, MV-rate bounds respected "
        f"{s['rate_bounds_respected']}, joint ranges respected {s['joint_ranges_respected']}"
    )
    return lines


def cmd_run(args) -> int:
    if args.controller is None:
        args.controller = "ampc"
        if args.preset not in (None, "paper", "tuned"):
            from mpclab.core.presets import read_preset

            args.controller = read_preset(args.preset, "ampc").controller or "ampc"
    cfg = _sim_config(args, args.controller)
    start, target = _move(args)
    _check_move(cfg, start, target)
    from mpclab.core.report import html_report, to_csv, to_json

    rec = _simulate(cfg, start, target, args.duration)
    print("\n".join(_summary_lines(rec)))
    _write(args.out, to_json(rec))
    if args.csv:
        _write(args.csv, to_csv(rec))
    if args.html:
        _write(args.html, html_report({args.controller: rec}, title="MPC Lab run"))
    return 0


def cmd_compare(args) -> int:
    start, target = _move(args)
    from mpclab.core.report import html_report, table3_text, to_json

    # every configuration (and preset) is checked before anything runs or is written
    configs = {name: _sim_config(args, name) for name in CONTROLLER_NAMES}
    for cfg in configs.values():
        _check_move(cfg, start, target)
    records = {}
    for name, cfg in configs.items():
        records[name] = _simulate(cfg, start, target, args.duration)
        _write(args.out_dir / f"{name}.json", to_json(records[name]))
    for rec in records.values():
        print("\n".join(_summary_lines(rec)))
    print()
    if args.preset is not None and args.preset != "paper":
        print(_table3_beside(records, "tuned" if args.preset == "tuned" else "preset"))
    else:
        print(table3_text(records))
    print(f"\nrun records: {', '.join(str(args.out_dir / (n + '.json')) for n in records)}")
    if args.html:
        _write(args.html, html_report(records, title="MPC Lab comparison"))
    return 0


def _table3_beside(records: dict, label: str) -> str:
    """Table 3's step figures: ours (from the preset) beside the paper's, and which wins."""
    from mpclab.core.tune import paper_comparison, table3_figures

    names = [n for n in records if n in PAPER_TABLE3]
    head = f"{'Parameter':<22}" + "".join(
        f"{n.upper() + ' ' + label:>16}{'paper':>10}{'':>3}" for n in names
    )
    lines = [head, "-" * len(head)]
    total = "".join(
        f"{records[n]['metrics']['solve_time']['total_s']:>16.4f}"
        f"{PAPER_TABLE3[n]['total_solve_time_s']:>10.4g}{'':>3}"
        for n in names
    )
    lines.append(f"{'Solution total time [s]':<22}{total}")
    rows = {n: paper_comparison(table3_figures(records[n]["metrics"]), n) for n in names}
    labels = {"overshoot_pct": "Overshoot [%]", "rise_time_s": "Rise time [s]"}
    labels["accuracy_pct"] = "Accuracy [%]"
    for i, row in enumerate(rows[names[0]]):
        cells = ""
        for n in names:
            r = rows[n][i]
            ours = "n/a" if r["ours"] is None else f"{r['ours']:.4f}"
            cells += f"{ours:>16}{r['paper']:>10.4g}{'  <' if r['better'] else '   ':>3}"
        lines.append(f"{labels[row['figure']] + ' ' + row['channel']:<22}{cells}")
    wins = sum(r["better"] for n in names for r in rows[n])
    lines.append(
        f"('<': strictly better than the paper; {wins} of {sum(len(v) for v in rows.values())})"
    )
    return "\n".join(lines)


def _add_tune_parsers(sub) -> None:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--controller", choices=CONTROLLER_NAMES, default="ampc")
    common.add_argument(
        "--moves",
        default=None,
        help="the suite: standard and random:N (N reachable moves drawn from --seed), comma "
        "separated (tune: standard,random:12; sweep: standard)",
    )
    common.add_argument("--seed", type=int, default=1, help="seed of the random moves (1)")
    common.add_argument(
        "--workers", type=int, default=1, help="worker processes on this machine (default 1)"
    )
    common.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run on a Ray cluster (host:port of its head; 'auto'): trials as Ray tasks",
    )
    common.add_argument(
        "--duration", type=_positive_float, default=STANDARD_DURATION_S, help="s per move (15)"
    )
    common.add_argument("--plant", choices=PLANT_KINDS, default="dynamic")
    common.add_argument(
        "--preset",
        metavar="FILE|tuned|paper",
        default=None,
        help="the configuration the settings are applied to (default paper)",
    )
    common.add_argument("--quiet", action="store_true", help="one line per trial, no bar")

    tune = sub.add_parser(
        "tune",
        parents=[common],
        help="optimise the MPC settings over a suite of moves (Optuna; Pareto front)",
    )
    tune.add_argument(
        "--trials", type=int, default=100, help="finished trials the study should hold (100)"
    )
    tune.add_argument("--study", help="study name (default mpclab-CONTROLLER)")
    tune.add_argument(
        "--storage",
        default="sqlite:///runs/tune.db",
        help="sqlite:///PATH or journal:PATH (Optuna's journal file); the same storage and "
        "study resume (default sqlite:///runs/tune.db)",
    )
    tune.add_argument("--out", type=Path, help="the preset file (default runs/tuned-CTRL.json)")
    tune.add_argument("--html", type=Path, help="Pareto front and importances (default: --out's)")
    tune.add_argument("--csv", type=Path, help="every trial (default: next to --out)")
    tune.add_argument("--space", type=Path, help="search space JSON: {name: {low, high, log}}")
    tune.add_argument(
        "--beat-paper",
        action="store_true",
        help="a constraint: beat the paper's Table 3 step figures on the standard move",
    )
    tune.add_argument("--sampler", choices=("tpe", "nsga2", "random"), default="tpe")
    tune.add_argument(
        "--pick",
        default=None,
        help="which front point the preset takes: knee (nearest the ideal, objectives scaled "
        "over the front) or an objective's name (default knee)",
    )
    tune.add_argument(
        "--validate",
        metavar="MOVES",
        help="pick by moves the study never tunes on, e.g. random:20@99,random:20@8 "
        "(random:N@SEED draws from SEED): every feasible front point and the base run on "
        "them, and the preset takes the lowest mean overshoot among the points that hold "
        "the hard bounds and the base's mean final error (+0.05 mm)",
    )

    sweep = sub.add_parser(
        "sweep", parents=[common], help="a grid over one or two settings: CSV and HTML"
    )
    sweep.add_argument(
        "--set",
        dest="sets",
        action="append",
        required=True,
        metavar="NAME=LOW:HIGH:COUNT[:log]",
        help="a swept setting (once or twice), e.g. prediction_horizon=5:30:6 or "
        "rate_weight=0.01:1:5:log, or NAME=a,b,c",
    )
    sweep.add_argument("--csv", type=Path, help="default runs/sweep-CONTROLLER.csv")
    sweep.add_argument("--html", type=Path, help="default runs/sweep-CONTROLLER.html")


def _check_counts(args) -> None:
    if args.workers < 1:
        raise UsageError(f"--workers: must be >= 1, got {args.workers}")
    if getattr(args, "trials", 1) < 1:
        raise UsageError(f"--trials: must be >= 1, got {args.trials}")


def _base_dict(args) -> dict:
    import json

    return json.loads(json.dumps(_preset_mpc(args, args.controller).to_dict()))


class _Progress:
    """A tqdm bar on a terminal; one line per trial under --quiet or without a terminal."""

    def __init__(self, total: int, quiet: bool, unit: str = "trial"):
        self.bar = None
        if not quiet and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit=unit, file=sys.stderr, dynamic_ncols=True)

    def update(self, line: str, postfix: str = "") -> None:
        if self.bar is not None:
            self.bar.update(1)
            if postfix:
                self.bar.set_postfix_str(postfix)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def cmd_tune(args) -> int:
    import shlex

    from mpclab.core import tune

    _check_counts(args)
    space = tuple(tune.load_space(args.space))
    spec = tune.TuneSpec(
        controller=args.controller,
        trials=args.trials,
        workers=args.workers,
        moves=args.moves or "standard,random:12",
        seed=args.seed,
        study=args.study,
        storage=args.storage,
        space=space,
        duration_s=args.duration,
        plant=args.plant,
        beat_paper=args.beat_paper,
        sampler=args.sampler,
        ray=args.ray,
        base=_base_dict(args),
    )
    if args.validate is not None and args.pick is not None:
        raise UsageError("--validate picks by the validation moves: give it or --pick")
    pick = "validation" if args.validate is not None else args.pick or "knee"
    if pick not in ("knee", *tune.OBJECTIVES) and args.validate is None:
        raise UsageError(
            f"--pick: knee or one of {', '.join(tune.OBJECTIVES)} (or --validate MOVES)"
        )
    if args.validate is not None:  # a bad or overlapping suite is refused before the study
        tune.validation_moves(spec, args.validate)
    out = args.out or Path("runs") / f"tuned-{args.controller}.json"
    html_path = args.html or out.with_suffix(".html")
    csv_path = args.csv or out.with_suffix(".csv")
    study = tune.create_study(spec)  # a mismatching resume is refused before anything runs
    done = len(tune.finished_trials(study))
    progress = _Progress(max(0, spec.trials - done), args.quiet)
    best = [math.inf]

    def report(summary: dict) -> None:
        if summary.get("feasible") and summary["values"]:
            best[0] = min(best[0], summary["values"][0])
        line = next(tune.iter_progress_lines(summary))
        progress.update(line, f"best feasible overshoot {best[0]:.3f} %")

    try:
        result = tune.run_study(spec, report=report)
    finally:
        progress.close()
    study = tune.load_study(spec)
    print(
        f"study {spec.study_name()} in {spec.storage}: {result.finished} finished trials "
        f"({result.ran} run now in {result.wall_s:.1f} s)"
    )
    _write(csv_path, tune.trials_csv(study))
    title = f"MPC Lab tuning: {args.controller.upper()}"
    # the page before a validation (which may run for minutes) and again with its pick
    _write(html_path, tune.study_html(study, title=title, pick=pick))
    validation, picked = None, None
    if pick != "validation":
        picked = tune.pick_trial(study, pick)
    elif tune.feasible_front(study):
        rows = tune.validate_front(spec, study, args.validate)
        chosen = tune.pick_validated(rows)
        picked = None if chosen is None else study.trials[chosen["trial"]]
        validation = {
            "moves": args.validate,
            "seed": spec.seed,
            "front": len(rows) - 1,
            "picked": None if chosen is None else tune.validation_figures(chosen),
            "base": tune.validation_figures(rows[-1]),
        }
        print(
            f"validation on {args.validate}: {len(rows) - 1} front points; the base: "
            f"mean overshoot {rows[-1]['mean_overshoot_pct']:.2f} %, final error "
            f"{rows[-1]['mean_final_error_mm']:.3f} mm"
        )
    if picked is not None and pick == "validation":
        _write(html_path, tune.study_html(study, title=title, picked=picked, pick=pick))
    if picked is None:
        why = "no front point passed the validation" if validation else "no feasible trial yet"
        print(f"{why}: no preset written", file=sys.stderr)
        print(f"trials: {csv_path}; front: {html_path}")
        return 1
    import json

    command = "mpclab " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    preset = tune.trial_preset(picked, spec, command=command, pick=pick)
    if validation is not None:
        preset["provenance"]["validation"] = validation
    _write(out, json.dumps(preset, indent=1) + "\n")
    obj = preset["provenance"]["objectives"]
    print(
        f"picked trial {picked.number} ({pick}): overshoot {obj['overshoot_pct']:.3f} %, "
        f"rise {obj['rise_time_s']:.3f} s, rmse/move {obj['rmse_rel']:.4f}, "
        f"p99 {obj['solve_time_p99_s'] * 1e6:.0f} us"
    )
    print(f"preset: {out}; trials: {csv_path}; front and importances: {html_path}")
    return 0


def cmd_sweep(args) -> int:
    from mpclab.core import tune

    _check_counts(args)
    axes = tuple(tune.parse_axis(s) for s in args.sets)
    if len(axes) > 2:
        raise UsageError("--set: a sweep takes one or two settings")
    spec = tune.SweepSpec(
        controller=args.controller,
        axes=axes,
        moves=args.moves or "standard",
        seed=args.seed,
        workers=args.workers,
        duration_s=args.duration,
        plant=args.plant,
        ray=args.ray,
        base=_base_dict(args),
    )
    points = spec.points()
    base = _preset_mpc(args, args.controller)
    for p in points:  # every point a valid configuration before anything runs
        tune.apply_settings(base, p)
    progress = _Progress(len(points), args.quiet, unit="point")

    def report(i: int, n: int, row: dict) -> None:
        settings = ", ".join(f"{a.name}={row[a.name]}" for a in axes)
        if "error" in row:
            progress.update(f"[{i}/{n}] {settings}: {row['error']}")
            return
        progress.update(
            f"[{i}/{n}] {settings}: overshoot {row['overshoot_pct']:.3f} %  rise "
            f"{row['rise_time_s']:.3f} s  rmse/move {row['rmse_rel']:.4f}  p99 "
            f"{row['solve_time_p99_s'] * 1e6:.0f} us  "
            f"{'feasible' if row['feasible'] else 'infeasible'}"
        )

    try:
        rows = tune.run_sweep(spec, report=report)
    finally:
        progress.close()
    stem = Path("runs") / f"sweep-{args.controller}"
    csv_path = args.csv or stem.with_suffix(".csv")
    html_path = args.html or stem.with_suffix(".html")
    _write(csv_path, tune.sweep_csv(rows))
    _write(html_path, tune.sweep_html(spec, rows))
    print(f"{len(rows)} points; CSV: {csv_path}; HTML: {html_path}")
    return 0


def cmd_bench(args) -> int:
    from mpclab.bench.cli import main as bench_main

    return bench_main(json_path=args.json, quick=args.quick, dompc=not args.no_dompc)


def cmd_serve(args) -> int:
    from mpclab.app.server import serve

    return serve(host=args.host, port=args.port, viser_port=args.viser_port)


COMMANDS = {
    "run": cmd_run,
    "compare": cmd_compare,
    "tune": cmd_tune,
    "sweep": cmd_sweep,
    "bench": cmd_bench,
    "serve": cmd_serve,
}


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return COMMANDS[args.command](args)
    except UsageError as exc:
        print(f"mpclab: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ValueError as exc:
        print(f"mpclab: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"mpclab: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
