"""`mpclab`: run, compare, bench and serve.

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
        "--qp-solver", choices=QP_SOLVERS, default="daqp", help="QP back end (default daqp)"
    )
    p.add_argument(
        "--nmpc-method",
        choices=NMPC_METHODS,
        default="rti",
        help="NMPC: rti (one QP per sample), sqp (converged), ipopt (default rti)",
    )
    p.add_argument(
        "--orientation-error",
        choices=ORIENTATION_ERRORS,
        default="log",
        help="log: rotation-vector error, no singularity (default); rpy: the "
        "paper's roll/pitch/yaw outputs, singular at pitch = +-90 deg",
    )
    p.add_argument("--prediction-horizon", type=int, default=5, help="samples (default 5)")
    p.add_argument("--control-horizon", type=int, default=3, help="samples (default 3)")
    p.add_argument(
        "--rate-bound-reading",
        choices=RATE_BOUND_READINGS,
        default="per_interval",
        help="the MV-rate bound of 10: deg/s per control interval (MATLAB's "
        "meaning, default) or deg/s^2",
    )
    p.add_argument(
        "--mv-rate-limit-deg",
        type=_positive_float,
        default=10.0,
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


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="mpclab",
        description="MPC Lab: Linear, Adaptive and Nonlinear MPC "
        "of an ABB IRB120 arm over joint-speed PID loops.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    run = sub.add_parser("run", help="simulate one controller on one move")
    run.add_argument("--controller", choices=CONTROLLER_NAMES, default="ampc")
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


def _sim_config(args, controller: str) -> SimulationConfig:
    try:
        mpc = MPCConfig(
            qp_solver=args.qp_solver,
            nmpc_method=args.nmpc_method,
            prediction_horizon=args.prediction_horizon,
            control_horizon=args.control_horizon,
            rate_bound_reading=args.rate_bound_reading,
            mv_rate_max=(math.radians(args.mv_rate_limit_deg),) * 6,
            orientation_error=args.orientation_error,
        )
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

    records = {}
    for name in CONTROLLER_NAMES:
        cfg = _sim_config(args, name)
        _check_move(cfg, start, target)
        records[name] = _simulate(cfg, start, target, args.duration)
        _write(args.out_dir / f"{name}.json", to_json(records[name]))
    for rec in records.values():
        print("\n".join(_summary_lines(rec)))
    print()
    print(table3_text(records))
    print(f"\nrun records: {', '.join(str(args.out_dir / (n + '.json')) for n in records)}")
    if args.html:
        _write(args.html, html_report(records, title="MPC Lab comparison"))
    return 0


def cmd_bench(args) -> int:
    from mpclab.bench.cli import main as bench_main

    return bench_main(json_path=args.json, quick=args.quick, dompc=not args.no_dompc)


def cmd_serve(args) -> int:
    from mpclab.app.server import serve

    return serve(host=args.host, port=args.port, viser_port=args.viser_port)


COMMANDS = {"run": cmd_run, "compare": cmd_compare, "bench": cmd_bench, "serve": cmd_serve}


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
