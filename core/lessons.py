"""Guided lessons: a preset, a short text for students, a move, a question, and the runs
that show the answer.

Each lesson has *variants* (the settings a student is asked to compare); :func:`run_lesson`
simulates them and :meth:`Lesson.check` says, from the recorded runs, whether the lesson's
claim holds. The tests run every lesson, so no lesson claims what the simulator does not do.

Units: SI inside; ``start_deg`` in degrees, targets as (x, y, z [m], roll, pitch, yaw [deg])
as the page shows them.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from mpclab.core.controllers import MPCConfig
from mpclab.core.presets import read_preset
from mpclab.core.report import make_run_record
from mpclab.core.robot import Robot
from mpclab.core.simulation import (
    STANDARD_START_DEG,
    STANDARD_TARGET,
    Simulation,
    SimulationConfig,
)

DEG = math.pi / 180.0


@dataclass(frozen=True)
class Variant:
    """One setting to try: a label and what it changes from the lesson's preset."""

    label: str
    controller: str | None = None
    mpc: dict = field(default_factory=dict)
    start_deg: tuple[float, ...] | None = None


@dataclass(frozen=True)
class Lesson:
    id: str
    title: str
    text: str  # what to watch, written for students
    question: str
    controller: str
    plant: str
    mpc: dict  # MPCConfig fields that differ from the paper's Tables 1-2
    start_deg: tuple[float, ...]
    targets: tuple[tuple[float, tuple[float, ...]], ...]  # (time s, pose in m and deg)
    duration_s: float
    variants: tuple[Variant, ...]
    answer: str  # what the runs show, for after the student has answered
    _check: Callable[[dict[str, dict]], tuple[bool, str]] = field(repr=False, compare=False)

    def simulation_config(self, variant: Variant | None = None) -> SimulationConfig:
        mpc = dict(self.mpc)
        controller = self.controller
        if variant is not None:
            mpc.update(variant.mpc)
            controller = variant.controller or controller
        return SimulationConfig(controller=controller, plant=self.plant, mpc=MPCConfig(**mpc))

    def start_q(self, variant: Variant | None = None) -> np.ndarray:
        start = variant.start_deg if variant is not None and variant.start_deg else self.start_deg
        return np.radians(start)

    def targets_si(self) -> list[tuple[float, np.ndarray]]:
        out = []
        for t, pose in self.targets:
            out.append((t, np.array(list(pose[:3]) + [v * DEG for v in pose[3:]])))
        return out

    def check(self, records: dict[str, dict]) -> tuple[bool, str]:
        return self._check(records)

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "title": self.title,
            "text": self.text,
            "question": self.question,
            "answer": self.answer,
            "controller": self.controller,
            "plant": self.plant,
            "mpc": self.mpc,
            "start_deg": list(self.start_deg),
            "targets": [{"t_s": t, "pose_m_deg": list(p)} for t, p in self.targets],
            "duration_s": self.duration_s,
            "variants": [
                {
                    "label": v.label,
                    "controller": v.controller,
                    "mpc": v.mpc,
                    "start_deg": list(v.start_deg) if v.start_deg else None,
                }
                for v in self.variants
            ],
        }


def run_variant(lesson: Lesson, variant: Variant | None = None) -> dict:
    """Simulate a lesson's move (or one variant of it) and return the run record."""
    sim = Simulation(lesson.simulation_config(variant), start_q=lesson.start_q(variant))
    targets = lesson.targets_si()
    T = sim.config.mpc.sample_time_s
    n = round(lesson.duration_s / T)
    for k in range(n):
        t = k * T
        for t_set, pose in targets:
            if abs(t - t_set) < T / 2:
                sim.set_target(pose)
        sim.step()
    return make_run_record(sim, start=0)


def run_lesson(lesson: Lesson) -> dict[str, dict]:
    return {v.label: run_variant(lesson, v) for v in lesson.variants}


# ------------------------------------------------------------------ helpers for checks
def _overshoot(rec, ch):
    return rec["metrics"]["channels"][ch]["overshoot_pct"] or 0.0


def _final_mm(rec):
    m = rec["metrics"]["channels"]
    return math.sqrt(sum(m[c]["final_error_mm"] ** 2 for c in ("x", "y", "z")))


def _path_length(rec):
    y = np.asarray(rec["y"], float)[:, :3]
    return float(np.sum(np.linalg.norm(np.diff(y, axis=0), axis=1)))


def _ready_pose_plus(dx, dy, dz, droll=0.0, dpitch=0.0, dyaw=0.0):
    y0 = Robot().pose(np.radians(STANDARD_START_DEG))
    return (
        round(y0[0] + dx, 4),
        round(y0[1] + dy, 4),
        round(y0[2] + dz, 4),
        round(math.degrees(y0[3]) + droll, 3),
        round(math.degrees(y0[4]) + dpitch, 3),
        round(math.degrees(y0[5]) + dyaw, 3),
    )


def _pose_at(q_deg):
    p = Robot().pose(np.radians(q_deg))
    return tuple(round(v, 4) for v in p[:3]) + tuple(round(math.degrees(v), 3) for v in p[3:])


def _standard_target_m_deg():
    return tuple(STANDARD_TARGET[:3]) + tuple(
        round(math.degrees(v), 6) for v in STANDARD_TARGET[3:]
    )


def _tuned_changes(controller: str) -> dict:
    """The MPCConfig fields where the shipped tuned preset of ``controller`` (a study's pick,
    core/tuned_presets) differs from the paper's Tables 1-2."""
    tuned, paper = read_preset("tuned", controller).mpc, MPCConfig()
    return {name: value for name, value in tuned.to_dict().items() if value != getattr(paper, name)}


# ---------------------------------------------------------------------------- lessons
def _check_horizon(r):
    short, long_ = _overshoot(r["p = 5"], "y"), _overshoot(r["p = 30"], "y")
    ok = short > 1.0 and long_ < 0.25 * short
    return ok, f"overshoot in y: {short:.2f} % with p = 5, {long_:.2f} % with p = 30"


def _check_linearisation(r):
    lmpc, ampc = r["LMPC"], r["AMPC"]
    ok = _final_mm(lmpc) > 10 * max(_final_mm(ampc), 1.0) and _final_mm(ampc) < 1.0
    return ok, (
        f"final position error: LMPC {_final_mm(lmpc):.1f} mm, AMPC "
        f"{_final_mm(ampc):.3f} mm; path length LMPC {_path_length(lmpc):.2f} m, "
        f"AMPC {_path_length(ampc):.2f} m"
    )


def _total_variation(rec):
    u = np.asarray(rec["u"], float)
    return float(np.abs(np.diff(u, axis=0)).sum() / DEG)


def _check_move_suppression(r):
    lo, hi = r["w_du = 0.044"], r["w_du = 20"]
    ok = (
        hi["metrics"]["rate_at_bound_steps"] < lo["metrics"]["rate_at_bound_steps"]
        and _total_variation(hi) < 0.9 * _total_variation(lo)
        and _overshoot(hi, "y") > _overshoot(lo, "y") + 5.0
    )
    return ok, (
        f"samples at the rate bound {lo['metrics']['rate_at_bound_steps']} -> "
        f"{hi['metrics']['rate_at_bound_steps']}; total command change "
        f"{_total_variation(lo):.0f} -> {_total_variation(hi):.0f} deg/s; overshoot in y "
        f"{_overshoot(lo, 'y'):.1f} -> {_overshoot(hi, 'y'):.1f} %"
    )


def _check_soft_bound(r):
    def violation(rec):
        return max(0.0, float(np.asarray(rec["y"], float)[:, 1].max()) - 0.10)

    paper, strict = violation(r["ECR = 500"]), violation(r["ECR = 1e5"])
    ok = paper > 0.05 and strict < 0.5 * paper
    return (
        ok,
        f"y beyond its 0.10 m bound by {paper * 1000:.0f} mm (ECR 500), "
        f"{strict * 1000:.0f} mm (ECR 1e5)",
    )


def _check_singular_wrist(r):
    lmpc, ampc = r["LMPC"], r["AMPC"]
    ok = _final_mm(lmpc) > 5.0 and _final_mm(ampc) < 1.0
    return ok, f"final position error: LMPC {_final_mm(lmpc):.1f} mm, AMPC {_final_mm(ampc):.3f} mm"


def _check_nonlinearity(r):
    ampc, nmpc = r["AMPC"], r["NMPC"]

    def rmse(rec):
        m = rec["metrics"]["channels"]
        return math.sqrt(sum(m[c]["rmse_m"] ** 2 for c in ("x", "y", "z")))

    ok = _final_mm(ampc) < 1.0 and _final_mm(nmpc) < 1.0 and rmse(nmpc) <= rmse(ampc) * 1.05
    st_a = ampc["metrics"]["solve_time"]["median_s"] * 1e6
    st_n = nmpc["metrics"]["solve_time"]["median_s"] * 1e6
    return ok, (
        f"position RMSE AMPC {rmse(ampc) * 1000:.1f} mm, NMPC {rmse(nmpc) * 1000:.1f} mm;"
        f" median step AMPC {st_a:.0f} us, NMPC {st_n:.0f} us"
    )


def _check_tuned(r):
    paper, tuned = r["paper's preset"], r["a study's pick"]

    def worst_overshoot(rec):
        return max(_overshoot(rec, c) for c in ("x", "y", "z"))

    def slowest_rise(rec):
        ch = rec["metrics"]["channels"]
        return max(ch[c]["rise_time_s"] or math.inf for c in ("x", "y", "z"))

    ok = (
        worst_overshoot(tuned) < 0.5 * worst_overshoot(paper)
        and slowest_rise(tuned) < slowest_rise(paper)
        and max(_final_mm(tuned), _final_mm(paper)) < 1.0
    )
    return ok, (
        f"largest overshoot in x, y, z: paper {worst_overshoot(paper):.2f} %, tuned "
        f"{worst_overshoot(tuned):.2f} %; slowest rise: paper {slowest_rise(paper):.2f} s, "
        f"tuned {slowest_rise(tuned):.2f} s; final error paper {_final_mm(paper):.4f} mm, "
        f"tuned {_final_mm(tuned):.4f} mm"
    )


@functools.cache
def lessons() -> tuple[Lesson, ...]:
    """The guided lessons, built on first use (their targets come from the robot model)."""
    return (
        Lesson(
            id="horizon",
            title="What the horizon sees",
            text=(
                "The MPC plans only p samples ahead. Here the joints may change speed by at "
                "most 2 deg/s per sample, so braking takes many samples. With p = 5 (50 ms) the "
                "controller does not see that it must start braking before it arrives. Move the "
                "target 0.2 m sideways and watch y; then set the prediction horizon to 30."
            ),
            question="Why does the short horizon overshoot, and what does the longer one cost?",
            controller="ampc",
            plant="ideal",
            mpc={"mv_rate_max": (2.0 * DEG,) * 6},
            start_deg=STANDARD_START_DEG,
            targets=((0.0, _ready_pose_plus(0.0, 0.2, 0.0)),),
            duration_s=4.0,
            variants=(Variant("p = 5"), Variant("p = 30", mpc={"prediction_horizon": 30})),
            answer=(
                "With p = 5 the plan ends before the arm arrives, so braking starts too late "
                "for the rate bound: y overshoots. With p = 30 the plan sees the arrival and "
                "brakes in time; each step solves a bigger prediction, so it costs more time."
            ),
            _check=_check_horizon,
        ),
        Lesson(
            id="linearisation",
            title="Linearisation error",
            text=(
                "The Linear MPC keeps the Jacobian of its start pose. Turn the base by 90 deg: "
                "the directions the model believes in are now wrong by 90 deg. Run it with LMPC, "
                "then with AMPC, which re-linearises at every sample."
            ),
            question="Where does the LMPC's model stop being true, and what does the arm do then?",
            controller="lmpc",
            plant="dynamic",
            mpc={},
            start_deg=STANDARD_START_DEG,
            targets=((0.0, _pose_at((90, 0, 0, 0, 90, 0))),),
            duration_s=6.0,
            variants=(Variant("LMPC", controller="lmpc"), Variant("AMPC", controller="ampc")),
            answer=(
                "Near its start the LMPC is as good as the AMPC; as the base turns, its fixed "
                "model pushes in the wrong directions, the path bends away and the arm ends far "
                "from the target. The AMPC's model is right at every sample."
            ),
            _check=_check_linearisation,
        ),
        Lesson(
            id="move-suppression",
            title="Move suppression",
            text=(
                "The MV-rate weight w_du penalises changes of the joint-speed command. Raise it "
                "from the paper's 0.044 to 20 and watch the joint-speed plot and y."
            ),
            question="What do you gain and what do you lose with a large MV-rate weight?",
            controller="ampc",
            plant="dynamic",
            mpc={},
            start_deg=STANDARD_START_DEG,
            targets=((0.0, _ready_pose_plus(0.0, 0.2, 0.0)),),
            duration_s=4.0,
            variants=(
                Variant("w_du = 0.044"),
                Variant("w_du = 20", mpc={"mv_rate_weights": (20.0,) * 6}),
            ),
            answer=(
                "The commands change more gently: they no longer run into the rate bound and "
                "change less in total, kinder to the motors and to a person nearby. But the "
                "controller now hesitates to change its command, also when it should brake: the "
                "arm overshoots and takes longer to settle."
            ),
            _check=_check_move_suppression,
        ),
        Lesson(
            id="soft-constraints",
            title="Soft constraints and the ECR",
            text=(
                "Here y must stay below 0.10 m, but the target asks for 0.20 m. The bound is "
                "soft: it may be violated at a price, the slack weight (ECR). Compare the paper's "
                "ECR of 500 with 1e5."
            ),
            question="Why does the paper's ECR hardly hold the bound?",
            controller="ampc",
            plant="dynamic",
            mpc={"output_max": (0.58, 0.10, 0.85, math.pi, math.pi, math.pi)},
            start_deg=STANDARD_START_DEG,
            targets=((0.0, (0.40, 0.20, 0.40, 180.0, 0.0, 150.0)),),
            duration_s=6.0,
            variants=(Variant("ECR = 500"), Variant("ECR = 1e5", mpc={"ecr": 1e5})),
            answer=(
                "Tracking costs (90 x error)^2 per output and sample, so 0.1 m of error weighs "
                "81 per sample, while 0.1 m of slack costs only 500 x 0.01 = 5: the controller "
                "buys the violation. A large ECR makes the slack expensive and the bound holds "
                "better; a hard bound would be ECR = infinity."
            ),
            _check=_check_soft_bound,
        ),
        Lesson(
            id="singular-wrist",
            title="A singular wrist",
            text=(
                "The arm starts with joint 5 at 0.5 deg: axes 4 and 6 almost line up and the "
                "Jacobian loses a direction (watch its condition number). Move the target "
                "sideways with LMPC, whose model stays the singular one, then with AMPC."
            ),
            question="Why can the LMPC not reach this target, while the AMPC can?",
            controller="lmpc",
            plant="dynamic",
            mpc={},
            start_deg=(0.0, 10.0, 20.0, 0.0, 0.5, 0.0),
            targets=((0.0, _pose_at((10, 20, 10, 10, 40, -10))),),
            duration_s=5.0,
            variants=(Variant("LMPC", controller="lmpc"), Variant("AMPC", controller="ampc")),
            answer=(
                "At the singular start one direction of motion is missing from the Jacobian; "
                "the LMPC keeps that model and never finds the missing direction. The AMPC's "
                "model changes as the wrist leaves the singularity."
            ),
            _check=_check_singular_wrist,
        ),
        Lesson(
            id="nonlinearity",
            title="The price of nonlinearity",
            text=(
                "The Nonlinear MPC predicts through the forward kinematics itself; the Adaptive "
                "MPC through a Jacobian frozen over the horizon. Make a large move with both and "
                "read the RMSE and the controller time per step."
            ),
            question="Is the NMPC's better model worth its price on this move?",
            controller="ampc",
            plant="dynamic",
            mpc={},
            start_deg=STANDARD_START_DEG,
            targets=((0.0, _pose_at((120, 30, 0, 0, 90, 0))),),
            duration_s=6.0,
            variants=(Variant("AMPC", controller="ampc"), Variant("NMPC", controller="nmpc")),
            answer=(
                "Over a 50 ms horizon the Jacobian hardly changes, so the AMPC's prediction is "
                "nearly as good as the NMPC's: the two track almost alike, and the NMPC pays "
                "for a Jacobian at every stage of the horizon. The paper's NMPC paid 100 times "
                "the AMPC's time; a real-time iteration pays much less."
            ),
            _check=_check_nonlinearity,
        ),
        Lesson(
            id="tuning",
            title="Tuning by optimisation",
            text=(
                "Instead of changing one weight at a time, let an optimiser try many settings on "
                "this move. Open the Tune tab and start a study on the current move: each trial "
                "runs the move with other weights and horizons, and the plot shows its overshoot "
                "against its rise time. The points nearest the lower left corner form the Pareto "
                "front. Click one of them to apply it to the arm and press Reset to run the move "
                'again with it; then press "Preset: paper" under Controls and Reset, and compare.'
            ),
            question=(
                "What does one point of the front give up against its neighbours, and what does "
                "the picked point gain over the paper's preset?"
            ),
            controller="ampc",
            plant="dynamic",
            mpc={},
            start_deg=STANDARD_START_DEG,
            targets=((0.0, _standard_target_m_deg()),),
            duration_s=6.0,
            variants=(
                Variant("paper's preset"),
                Variant("a study's pick", mpc=_tuned_changes("ampc")),
            ),
            answer=(
                "No point of the front is better in every objective: moving along it, less "
                "overshoot costs rise time and the other way round, so picking a point is a "
                "choice, not a result. The shipped tuned AMPC preset, the pick of a 300-trial "
                "study (mpclab tune), overshoots far less than the paper's weights on the standard "
                "move and still rises sooner in x and z; y rises a little later. The optimiser "
                "only knows the moves it was scored on: a study on one move may tune for that "
                "move alone."
            ),
            _check=_check_tuned,
        ),
    )
