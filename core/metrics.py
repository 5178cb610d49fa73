"""The paper's step-response metrics, as pure functions over a recorded run.

Per output channel, for a move from y0 (the output when the set-point changed) to the
target r, with ``e(t) = r - y(t)`` (angles wrapped into (-180, 180] deg) and the step
``s = e(t0)``:

* rise time: 10 % -> 90 % of the step (first crossings), s;
* overshoot: the peak beyond the target as % of the step (0 when it never passes);
* accuracy: 100 (1 - |e(t_end)| / |s|) %;
* RMSE of e over the move (m or rad);
* settling time (2 %): from t0 until |e| stays within 2 % of |s|, s;
* final error |e(t_end)| in mm or deg.

Besides the channels, ``orientation`` gives the angle between the tool's and the target's
orientation (final, RMSE; deg), which does not depend on the rpy representation.

A channel whose step is below 1 cm (positions) or 1 deg (angles) reports the metrics that
are relative to the step (rise, overshoot, accuracy, settling) as ``None``: not applicable.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from mpclab.core.robot import CHANNELS, wrap_angle

MIN_STEP_M = 0.01
MIN_STEP_RAD = math.radians(1.0)
SETTLING_BAND = 0.02

#: The paper's Table 3 (15 s simulated, MATLAB/Simulink). RMSE of LMPC x: Table 3 prints
#: 0.003 m, the text 0.033 m; the text's figure is kept.
PAPER_TABLE3: dict[str, dict[str, Any]] = {
    "lmpc": {
        "total_solve_time_s": 5.13,
        "x": {"overshoot_pct": 7.72, "rise_time_s": 1.762, "accuracy_pct": 96.06, "rmse": 0.033},
        "y": {"overshoot_pct": 0.508, "rise_time_s": 3.558, "accuracy_pct": 98.02, "rmse": 0.0162},
        "z": {"overshoot_pct": 0.06, "rise_time_s": 2.308, "accuracy_pct": 98.41, "rmse": 0.0233},
    },
    "nmpc": {
        "total_solve_time_s": 975.0,
        "x": {"overshoot_pct": 0.336, "rise_time_s": 2.145, "accuracy_pct": 99.97, "rmse": 0.0222},
        "y": {"overshoot_pct": 0.134, "rise_time_s": 1.053, "accuracy_pct": 99.85, "rmse": 0.013},
        "z": {"overshoot_pct": 0.508, "rise_time_s": 1.273, "accuracy_pct": 99.97, "rmse": 0.0175},
    },
    "ampc": {
        "total_solve_time_s": 9.48,
        "x": {"overshoot_pct": 0.312, "rise_time_s": 2.343, "accuracy_pct": 99.85, "rmse": 0.023},
        "y": {"overshoot_pct": 0.505, "rise_time_s": 1.039, "accuracy_pct": 99.82, "rmse": 0.012},
        "z": {"overshoot_pct": 1.998, "rise_time_s": 0.977, "accuracy_pct": 99.67, "rmse": 0.0179},
    },
}


def _first_crossing(t: np.ndarray, progress: np.ndarray, level: float) -> float | None:
    idx = np.nonzero(progress >= level)[0]
    if len(idx) == 0:
        return None
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    # linear interpolation between the samples around the crossing
    p0, p1 = progress[i - 1], progress[i]
    frac = (level - p0) / (p1 - p0) if p1 != p0 else 0.0
    return float(t[i - 1] + frac * (t[i] - t[i - 1]))


def channel_metrics(t, output, target, is_angle: bool) -> dict:
    """Metrics of one channel over a move: t (N,) s, output (N,), target scalar or (N,)."""
    t = np.asarray(t, float)
    y = np.asarray(output, float)
    r = np.broadcast_to(np.asarray(target, float), y.shape)
    error = r - y
    if is_angle:
        error = wrap_angle(error)
    step = float(error[0]) if len(error) else 0.0
    final = float(error[-1]) if len(error) else 0.0
    rmse = float(np.sqrt(np.mean(error**2))) if len(error) else 0.0
    scale = 180.0 / math.pi if is_angle else 1000.0
    out = {
        "step": step,
        "rmse_rad" if is_angle else "rmse_m": rmse,
        "final_error_deg" if is_angle else "final_error_mm": abs(final) * scale,
        "rise_time_s": None,
        "overshoot_pct": None,
        "accuracy_pct": None,
        "settling_time_s": None,
        "applicable": False,
    }
    min_step = MIN_STEP_RAD if is_angle else MIN_STEP_M
    if abs(step) < min_step or len(t) < 2:
        return out
    progress = 1.0 - error / step  # 0 at the start, 1 on target
    t10 = _first_crossing(t, progress, 0.1)
    t90 = _first_crossing(t, progress, 0.9)
    out["applicable"] = True
    out["rise_time_s"] = (t90 - t10) if (t10 is not None and t90 is not None) else None
    out["overshoot_pct"] = float(max(0.0, np.max(progress) - 1.0) * 100.0)
    out["accuracy_pct"] = float(100.0 * (1.0 - abs(final) / abs(step)))
    outside = np.nonzero(np.abs(error) > SETTLING_BAND * abs(step))[0]
    if len(outside) == 0:
        out["settling_time_s"] = 0.0
    elif outside[-1] < len(error) - 1:
        out["settling_time_s"] = float(t[outside[-1] + 1] - t[0])
    return out


def _rpy_matrices(rpy: np.ndarray) -> np.ndarray:
    """(N, 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll) of (N, 3) URDF roll, pitch, yaw."""
    r, p, y = rpy[:, 0], rpy[:, 1], rpy[:, 2]
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], axis=-1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], axis=-1),
            np.stack([-sp, cp * sr, cp * cr], axis=-1),
        ],
        axis=-2,
    )


def orientation_metrics(rpy, target_rpy) -> dict:
    """The angle between the tool's orientation and the target's, free of the rpy
    representation (which is ambiguous at pitch = +-90 deg): final and RMSE, deg."""
    rpy = np.asarray(rpy, float).reshape(-1, 3)
    target = np.broadcast_to(np.asarray(target_rpy, float), rpy.shape)
    if len(rpy) == 0:
        return {"final_error_deg": 0.0, "rmse_deg": 0.0, "initial_error_deg": 0.0}
    rel = np.einsum("nji,njk->nik", _rpy_matrices(target), _rpy_matrices(rpy))  # R_t^T R
    # the angle of rel from its cosine (the trace) and its sine (the skew part, the norm of
    # pin.log3's sin(angle) axis) through atan2: exact at every angle, where the arccos of
    # the trace alone loses half the digits near 0 (1e-7 rad came back 8e-9 rad off)
    cos_angle = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    skew = rel - np.swapaxes(rel, 1, 2)
    sin_angle = 0.5 * np.sqrt(skew[:, 2, 1] ** 2 + skew[:, 0, 2] ** 2 + skew[:, 1, 0] ** 2)
    angle = np.degrees(np.arctan2(sin_angle, cos_angle))
    return {
        "final_error_deg": float(angle[-1]),
        "rmse_deg": float(np.sqrt(np.mean(angle**2))),
        "initial_error_deg": float(angle[0]),
    }


def solve_time_summary(solve_time_s, sample_time_s: float) -> dict:
    st = np.asarray(solve_time_s, float)
    if len(st) == 0:
        return {
            "steps": 0,
            "total_s": 0.0,
            "median_s": None,
            "p99_s": None,
            "max_s": None,
            "deadline_misses": 0,
        }
    ordered = np.sort(st)  # one sort for both quantiles (np.percentile cost ~5x more here)
    return {
        "steps": len(st),
        "total_s": float(st.sum()),
        "median_s": _quantile(ordered, 0.5),
        "p99_s": _quantile(ordered, 0.99),
        "max_s": float(ordered[-1]),
        "deadline_misses": int(np.count_nonzero(st > sample_time_s)),
    }


def _quantile(ordered: np.ndarray, q: float) -> float:
    """The q-quantile of sorted values, linearly interpolated (numpy's default method)."""
    pos = q * (len(ordered) - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(ordered) - 1)
    return float(ordered[lo] + (ordered[hi] - ordered[lo]) * (pos - lo))


def run_metrics(
    t,
    y,
    target,
    solve_time_s,
    sample_time_s: float,
    *,
    ok=None,
    fallback=None,
    slack=None,
    mv_at_bound=None,
    rate_at_bound=None,
    status=None,
    start: int = 0,
) -> dict:
    """Metrics of the move that starts at sample ``start`` (the last set-point change).

    ``t`` (N,), ``y`` (N, 6), ``target`` (N, 6) or (6,), ``solve_time_s`` (N,).
    """
    t = np.asarray(t, float)[start:]
    y = np.asarray(y, float)[start:]
    target = np.asarray(target, float)
    target = target[start:] if target.ndim == 2 else np.broadcast_to(target, y.shape)
    channels = {}
    for j, name in enumerate(CHANNELS):
        channels[name] = channel_metrics(t, y[:, j], target[:, j], is_angle=j >= 3)
    st = np.asarray(solve_time_s, float)[start:]
    orientation = orientation_metrics(y[:, 3:], target[:, 3:])
    out = {
        "move_start_s": float(t[0]) if len(t) else 0.0,
        "channels": channels,
        "orientation": orientation,
        "solve_time": solve_time_summary(st, sample_time_s),
    }
    if ok is not None:
        out["failed_solves"] = int(np.sum(~np.asarray(ok[start:], bool)))
    if fallback is not None:
        fb = np.asarray(fallback[start:], dtype=object)
        out["fallbacks"] = int(np.count_nonzero(fb != None))  # noqa: E711 (elementwise)
        out["decelerations"] = sum(1 for f in fb if f == "decelerate")
    if slack is not None:
        out["slack_active_steps"] = int(np.sum(np.asarray(slack[start:], float) > 1e-9))
    if mv_at_bound is not None:
        out["mv_at_bound_steps"] = int(np.sum(np.asarray(mv_at_bound[start:]) > 0))
    if rate_at_bound is not None:
        out["rate_at_bound_steps"] = int(np.sum(np.asarray(rate_at_bound[start:]) > 0))
    if status is not None:
        counts: dict[str, int] = {}
        for s in status[start:]:
            counts[s] = counts.get(s, 0) + 1
        out["status_counts"] = counts
    # completed: every position channel with a step settled, within 1 mm at the end, and
    # the orientation within 0.1 deg (as a rotation angle: rpy channels can disagree with the
    # rotation near pitch = +-90 deg)
    positions = [channels[c] for c in ("x", "y", "z")]
    out["completed"] = bool(
        all(c["settling_time_s"] is not None for c in positions if c["applicable"])
        and all(c["final_error_mm"] < 1.0 for c in positions)
        and orientation["final_error_deg"] < 0.1
    )
    return out


# -- is the closed loop stable? -------------------------------------------------------------
#: The recent stretch of a run that :func:`stability` judges [s].
STABILITY_WINDOW_S = 2.0
#: A joint whose torque sits at its limit for more than this fraction of the window is
#: saturated.
SATURATED_FRACTION = 0.5
#: Hysteresis of the reversal count: a joint's acceleration reverses when it swings from
#: above +h to below -h (or back), h the larger of REVERSAL_ACCELERATION [rad/s^2] and
#: REVERSAL_FRACTION of its largest magnitude in that half of the window. Smaller wobbles
#: (the jitter on a move's acceleration) are not counted.
REVERSAL_ACCELERATION = 0.3
REVERSAL_FRACTION = 0.1
#: Oscillations are judged over at least this stretch of a run [s] (a move's first second
#: can ring).
MIN_OSCILLATION_SPAN_S = 1.5
#: Oscillations are looked for above this frequency [Hz] (a move's own back and forth is
#: slower).
OSCILLATION_MIN_HZ = 5.0
#: An oscillation whose amplitude in the second half of the window is below this fraction
#: of the first half's dies out: a lightly damped loop ringing after a change, not
#: sustained.
DECAY_RATIO = 0.5
#: Reversals per second, in each half of the window, from which a joint oscillates.
OSCILLATION_REVERSALS_PER_S = 2 * 5.0
#: A joint at its range limit within this [rad] is held at its hard stop.
HARD_STOP_TOLERANCE = 1e-6
#: The joint's speed oscillates this many times more than the MPC's command to it at the
#: oscillation's frequency: the joint's own speed loop makes the oscillation.
LOOP_AMPLIFICATION = 2.0


def _reversals(a: np.ndarray, threshold: float) -> int:
    """Alternations of a (n,) between > threshold and < -threshold."""
    s = np.where(a > threshold, 1, np.where(a < -threshold, -1, 0))
    s = s[s != 0]
    return int(np.count_nonzero(s[1:] != s[:-1]))


def _verdict(verdict: str, reason: str, joint=None, frequency_hz=None, **extra) -> dict:
    return {
        "verdict": verdict,
        "reason": reason,
        "joint": joint,
        "frequency_hz": frequency_hz,
        **extra,
    }


def stability(
    t,
    q,
    qd,
    u,
    target,
    y,
    *,
    tau=None,
    limits=None,
    window_s: float = STABILITY_WINDOW_S,
) -> dict:
    """Is the closed loop stable, judged over the last ``window_s`` of a run, in words.

    ``t`` (N,) s; ``q``, ``qd`` (N, 6) joints [rad, rad/s] at each sample; ``u`` (N, 6) the
    joint-speed command applied from that sample on [rad/s]; ``target`` (6,) or (N, 6) and
    ``y`` (N, 6) poses (m, rad). Optional: ``tau`` (N, 6) the joint torques [N m] (the
    dynamic plant's ``tau`` after each control period), and ``limits`` (a
    :class:`core.robot.JointLimits`: ``lower``, ``upper`` [rad], ``velocity`` [rad/s],
    ``effort`` [N m]) for the hard stops, the torque limits and the joint speeds' scale.

    Returns ``{"verdict", "reason", "joint", "frequency_hz", "window_s"}``; ``joint`` is
    1-based (or None). The verdict, first that applies:

    * ``"diverging"``: a state that is not a number, or joint speeds beyond twice their
      limits;
    * ``"saturated"``: a joint's torque at its limit more than half of the window, or a joint
      held at its hard stop;
    * ``"oscillating"``: a joint's acceleration reverses at least 10 times a second in both
      halves of the window (REVERSAL_ACCELERATION, REVERSAL_FRACTION): a sustained
      oscillation of the joint speeds, faster than 5 Hz, not the few reversals of a move
      nor a ringing that dies out (DECAY_RATIO)
      (``loop_amplification`` is then how many times more the joint's speed swings than
      its command at that frequency: above 2, its own speed loop). Judged over 1.5 s at
      least. The joint named is the one that feeds the oscillation most (the largest power
      its torque puts into it, when ``tau`` is given) or else the one that swings most
      relative to its speed limit. Its frequency is
      the peak of the spectrum of the joint accelerations, as sampled (a loop oscillating
      faster than half the sample rate shows at its alias);
    * ``"stable"``.
    """
    t = np.asarray(t, float).reshape(-1)
    n_all = len(t)
    if n_all == 0:
        return _verdict("stable", "no samples yet", window_s=0.0)
    keep = t >= t[-1] - window_s - 1e-9
    sel = np.nonzero(keep)[0]
    t = t[sel]
    q, qd, u, y = (np.asarray(a, float).reshape(n_all, 6)[sel] for a in (q, qd, u, y))
    target = np.asarray(target, float)
    target = target.reshape(n_all, 6)[sel] if target.ndim == 2 else np.broadcast_to(target, y.shape)
    tau = None if tau is None else np.asarray(tau, float).reshape(n_all, 6)[sel]
    span = float(t[-1] - t[0])
    base = {"window_s": span}

    for name, arr in (("joint angle", q), ("joint speed", qd), ("tool pose", y)):
        bad = ~np.isfinite(arr)
        if bad.any():
            j = int(np.nonzero(bad.any(axis=0))[0][0])
            return _verdict(
                "diverging",
                f"the {name} of joint {j + 1} is no longer a number: the simulation diverged"
                if name != "tool pose"
                else "the tool pose is no longer a number: the simulation diverged",
                j + 1 if name != "tool pose" else None,
                **base,
            )
    if tau is not None and not np.all(np.isfinite(tau)):
        j = int(np.nonzero((~np.isfinite(tau)).any(axis=0))[0][0])
        return _verdict(
            "diverging",
            f"the torque of joint {j + 1} is no longer a number: the simulation diverged",
            j + 1,
            **base,
        )
    if limits is not None:
        vmax = np.asarray(limits.velocity, float)
        over = np.abs(qd).max(axis=0) / vmax
        j = int(np.argmax(over))
        if over[j] > 2.0:
            return _verdict(
                "diverging",
                f"joint {j + 1} spins at {math.degrees(np.abs(qd[:, j]).max()):.0f} deg/s, "
                f"{over[j]:.0f} times its speed limit: its speed loop has run away",
                j + 1,
                **base,
            )
        if tau is not None:
            effort = np.asarray(limits.effort, float)
            at_limit = np.mean(np.abs(tau) >= effort * (1 - 1e-6), axis=0)
            j = int(np.argmax(at_limit))
            if at_limit[j] > SATURATED_FRACTION:
                return _verdict(
                    "saturated",
                    f"joint {j + 1}'s torque is at its limit ({effort[j]:g} N m) "
                    f"{100 * at_limit[j]:.0f} % of the last {span:.1f} s: its PID gains are "
                    "too high (kp or kd) for its inertia, or the move asks more than its "
                    "motor gives",
                    j + 1,
                    **base,
                )
        lower, upper = np.asarray(limits.lower, float), np.asarray(limits.upper, float)
        held = ((q <= lower + HARD_STOP_TOLERANCE) | (q >= upper - HARD_STOP_TOLERANCE)).any(axis=0)
        if held.any():
            j = int(np.nonzero(held)[0][0])
            side = lower[j] if q[-1, j] <= (lower[j] + upper[j]) / 2 else upper[j]
            return _verdict(
                "saturated",
                f"joint {j + 1} hit its hard stop at {math.degrees(side):.0f} deg",
                j + 1,
                **base,
            )

    if len(t) < 8 or span < MIN_OSCILLATION_SPAN_S:
        return _verdict(
            "stable", f"no saturation; too short a stretch ({span:.1f} s) to judge yet", **base
        )
    dt = span / (len(t) - 1)
    acc = np.diff(qd, axis=0) / dt  # (n-1, 6) rad/s^2
    half = len(acc) // 2
    need = OSCILLATION_REVERSALS_PER_S * span / 2
    rev = np.array(
        [
            [
                _reversals(
                    part[:, j],
                    max(REVERSAL_ACCELERATION, REVERSAL_FRACTION * np.abs(part[:, j]).max()),
                )
                for j in range(6)
            ]
            for part in (acc[:half], acc[half:])
        ]
    )
    oscillating = (rev >= need).all(axis=0)
    if oscillating.any():
        w = np.hanning(len(acc))[:, None]
        spec_q = np.fft.rfft((acc - acc.mean(axis=0)) * w, axis=0)
        freqs = np.fft.rfftfreq(len(acc), dt)
        above = np.nonzero(freqs >= OSCILLATION_MIN_HZ)[0]
        k = int(above[np.argmax(np.abs(spec_q[above][:, oscillating]).sum(axis=1))])
        f = float(freqs[k])
        # sustained, or dying out: each half's amplitude at that frequency
        halves = []
        for part in (acc[:half], acc[half:]):
            probe = np.exp(-2j * math.pi * f * dt * np.arange(len(part))) * np.hanning(len(part))
            halves.append(np.abs(probe @ (part - part.mean(axis=0))))
        oscillating &= halves[1] >= DECAY_RATIO * halves[0]
    if oscillating.any():
        speed_amplitude = np.abs(spec_q[k]) / (2 * math.pi * max(f, 1e-9)) * 4 / len(acc)
        if tau is not None:  # the joint whose torque feeds the oscillation most
            band = slice(max(k - 2, 1), k + 3)
            d = (qd[1:] - qd[1:].mean(axis=0)) * w
            g = (tau[:-1] - tau[:-1].mean(axis=0)) * w
            power = np.real(np.fft.rfft(g, axis=0)[band] * np.conj(np.fft.rfft(d, axis=0)[band]))
            score = np.where(oscillating, power.sum(axis=0), -np.inf)
        else:
            scale = np.asarray(limits.velocity, float) if limits is not None else np.ones(6)
            score = np.where(oscillating, speed_amplitude / scale, -np.inf)
        j = int(np.argmax(score))
        du = np.diff(u[:, j]) / dt  # the command's rate, as the joint's acceleration
        spec_u = np.fft.rfft((du - du.mean()) * w[:, 0])
        gain = float(np.abs(spec_q[k, j]) / max(np.abs(spec_u[k]), 1e-12))
        size = f"{math.degrees(speed_amplitude[j]):.2g} deg/s"
        if gain >= LOOP_AMPLIFICATION:
            reason = (
                f"the joint-speed loop of joint {j + 1} oscillates at {f:.0f} Hz ({size}, "
                f"{gain:.0f} times the command it follows): its PID loop is underdamped, "
                "its kp too low for its ki or its ki too high"
            )
        else:
            reason = (
                f"the speed command to joint {j + 1} oscillates at {f:.0f} Hz ({size}) and "
                "the joint follows it: the MPC and the joint-speed loops oscillate together "
                "(a speed loop too slow for the MPC, its kp too low; or the MPC's weights)"
            )
        return _verdict("oscillating", reason, j + 1, f, loop_amplification=gain, **base)

    error_mm = 1000 * float(np.linalg.norm(target[-1, :3] - y[-1, :3]))
    speed = float(np.abs(qd[-1]).max())
    state = "at rest" if speed < 1e-3 else "moving"
    return _verdict(
        "stable",
        f"no oscillation, no saturation over the last {span:.1f} s; the tool is {state}, "
        f"{error_mm:.1f} mm from its target",
        **base,
    )
