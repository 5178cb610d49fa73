"""The printed table of a bench result (``run_bench``'s dict): one row per variant, the
median per scenario, the do-mpc comparison."""

from __future__ import annotations

from mpclab.bench.protocol import TARGET_DOMPC_RATIO, WARMUP_STEPS
from mpclab.bench.variants import RTI_M5


def fmt_time(s) -> str:
    """A duration [s] as us, ms or s."""
    if s is None:
        return "-"
    if s < 1e-3:
        return f"{s * 1e6:.1f} us"
    if s < 1.0:
        return f"{s * 1e3:.2f} ms"
    return f"{s:.2f} s"


_t = fmt_time


def _target_text(limit, verdict) -> str:
    if limit is None:
        return "-"
    return f"<={limit * 1e6:g}us {verdict}"


def _mem_text(m) -> str:
    if not m:
        return "-"
    if "error" in m:
        return "error"
    if m.get("peak_rss_mb") is None:
        return "-"
    g = m.get("growth_mb")
    return f"{m['peak_rss_mb']:.0f} (+{g:.1f})" if g is not None else f"{m['peak_rss_mb']:.0f}"


def format_table(res: dict) -> str:
    p = res["protocol"]
    lines = []
    lines.append(
        f"MPC Lab bench ({'quick' if res['quick'] else 'full'}): {len(p['scenarios'])} "
        f"scenario(s) x {len(p['plants'])} plants ({', '.join(p['plants'])}), "
        f"{p['steps_per_run']} steps per run (IPOPT {p['steps_per_run_ipopt']}), "
        f"T = {p['sample_time_s'] * 1e3:g} ms"
    )
    lines.append(
        f"warm-up excluded: the first {p['warmup_steps_dropped']} steps of every run "
        "are dropped from every figure below"
    )
    lines.append(
        "step = StepRecord.solve_time_s (linearisation + QP/NLP build + solve), "
        "pooled over all runs of the variant"
    )
    m = res["machine"]
    lines.append(
        f"machine: {m['cpu']} x{m['cpus']}, Python {m['python']}, commit "
        f"{m['git_commit']}; load average before {res.get('loadavg_before')} after "
        f"{res.get('loadavg_after')}"
    )
    lines.append(
        "scenarios: "
        + "; ".join(
            f"{n} ({'reachable' if s['reachable'] else 'NOT REACHABLE'})"
            for n, s in res["scenarios"].items()
            if s["used"]
        )
    )
    lines.append("")
    head = (
        f"{'variant':<16}{'median':>10}{'p99':>10}{'max':>10}  {'median target':<15}"
        f"{'p99<1ms':<8}{'iter med/max':>13}{'RTF dyn':>9}{'RTF ideal':>10}{'fail':>6}"
        f"  peak RSS MB (+ctrl)"
    )
    lines.append(head)
    lines.append("-" * len(head))
    for key, r in res["results"].items():
        st = r["step_time_s"]
        it = r["iterations"]
        it_text = f"{it['median']:g}/{it['max']}"
        rtf = r["real_time_factor"]
        lines.append(
            f"{key:<16}{_t(st['median']):>10}{_t(st['p99']):>10}{_t(st['max']):>10}  "
            f"{_target_text(r['target_median_s'], r['verdict']['median']):<15}"
            f"{r['verdict']['p99']:<8}{it_text:>13}"
            f"{rtf.get('dynamic', 0):>9.1f}{rtf.get('ideal', 0):>10.1f}"
            f"{r['failed_solves']:>6}  {_mem_text(r['memory'])}"
        )
    for key, e in res.get("errors", {}).items():
        lines.append(f"{key:<16} ERROR: {e}")
    lines.append(
        "iter: QP iterations per step (nmpc-sqp: summed over its Gauss-Newton QPs; "
        "nmpc-ipopt: IPOPT iterations)"
    )
    lines.append(
        "RTF: simulated s / wall s of the whole closed loop (controller + plant); "
        "peak RSS: of a fresh worker process (VmHWM), (+ctrl) = growth from building and "
        "running the variant"
    )
    if len(p["scenarios"]) > 1 and res["results"]:
        lines.append("")
        names = p["scenarios"]
        w = max(len(n) for n in names) + 2
        lines.append("median step per scenario (both plants):")
        lines.append(f"{'variant':<16}" + "".join(f"{n:>{w}}" for n in names))
        for key, r in res["results"].items():
            lines.append(
                f"{key:<16}"
                + "".join(f"{_t(r['per_scenario'][n]['median_s']):>{w}}" for n in names)
            )
    lines.append("")
    lines.extend(_dompc_lines(res.get("dompc")))
    lines.append(f"bench wall time {res.get('wall_time_s', 0):.1f} s")
    return "\n".join(lines)


def _dompc_lines(d) -> list[str]:
    if not d:
        return []
    if not d.get("available"):
        reason = d.get("skipped", "")
        if reason == "--no-dompc":
            return ["do-mpc: skipped (--no-dompc)"]
        return [f"do-mpc: not installed, row skipped: {reason}"]
    if "error" in d:
        return [f"do-mpc: FAILED: {d['error']}"]
    st = d["step_time_s"]
    out = [
        f"do-mpc {d['version']} (CasADi + IPOPT), the same NMPC problem, closed loop: "
        f"{d['scenario']} scenario, {d['plant']} plant, {d['steps']} steps, first "
        f"{WARMUP_STEPS} dropped; mpc.make_step timed",
        f"{'do-mpc':<16}{_t(st['median']):>10}{_t(st['p99']):>10}{_t(st['max']):>10}  "
        f"IPOPT iter {d['iterations']['median']:g}/{d['iterations']['max']}, failed "
        f"{d['failed_solves']}, setup {d['setup_s']:.2f} s, peak RSS MB {_mem_text(d['memory'])}",
        f"{'':16}of which inside CasADi's nlpsol call (IPOPT + CasADi evaluations): median "
        f"{_t(d.get('nlpsol_wall_median_s'))}; the rest is do-mpc's Python around it",
    ]
    ours = d["ours_same_loop_median_s"]
    for key, med in ours.items():
        ratio = d["ratio"].get(key)
        tail = ""
        if key == "nmpc-rti/daqp":
            tail = f"   target >= {TARGET_DOMPC_RATIO:g}x {d['verdict']}"
        elif key == RTI_M5.key:
            tail = "   (ours in do-mpc's shape: 5 free moves" + (
                ", rpy errors)" if "orientation_error" in RTI_M5.overrides else ")"
            )
        elif key == "nmpc-ipopt":
            tail = "   (ours through IPOPT; our NLP also has rate and output bounds)"
        out.append(
            f"  ratio do-mpc / {key:<16} = {ratio:8.1f}x  (ours {_t(med)} on the same loop){tail}"
        )
    out.append(
        "  differences: do-mpc's 5 moves are all free (ours: m = 3, blocked); its NLP "
        "has MV bounds only (ours adds"
    )
    out.append(
        "  MV-rate bounds and soft output bounds); its angle errors are wrapped rpy; "
        "IPOPT at do-mpc's defaults (benchmarks/README.md)"
    )
    return out
