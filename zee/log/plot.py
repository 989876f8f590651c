"""``zee log plot``: set-point vs measured position per actuated joint, goals shaded by outcome."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

from schemas.hand import HandInfo
from schemas.messages import GoalStatus, HandState, JointSetpoint
from zee import bus
from zee.log.files import LogError, log_files
from zee.log.goals import hand_topics, recorded_goals
from zee.log.reader import decode, iter_log


def _goal_color(status: str | None) -> str:
    if status in (GoalStatus.SUCCEEDED, GoalStatus.HOLDING_OBJECT):
        return "tab:green"
    if status is None:
        return "tab:gray"  # no result recorded (still running when the log ended)
    if status in (GoalStatus.CANCELLED, GoalStatus.PREEMPTED):
        return "tab:orange"
    return "tab:red"


def plot_hand(
    paths: Iterable[str | Path],
    hand: str,
    output: str | Path,
    *,
    width: int = 1600,
    height: int = 900,
    joints: Sequence[str] | None = None,
    space: bus.KeySpace | None = None,
) -> Path:
    """PNG of ``width`` x ``height`` px: set-point vs measured position per actuated joint over time,
    goal phases shaded (green: succeeded/holding, orange: cancelled/preempted, red: failed, grey:
    no result). Actuated joints come from the recorded model, else from the set-points."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:
        raise LogError("log plot needs matplotlib: pip install matplotlib") from None
    if width < 200 or height < 150:
        raise LogError("the plot needs at least 200 x 150 pixels")
    space = space or bus.KeySpace()
    paths = log_files(paths)
    keys = space.hand(hand)
    state_t: list[int] = []
    measured: dict[str, list[tuple[int, float]]] = {}
    reference: dict[str, list[tuple[int, float]]] = {}
    actuated: list[str] | None = None
    start: int | None = None
    for m in iter_log(paths, topics=hand_topics(space, hand)):
        start = m.log_time if start is None else min(start, m.log_time)
        if m.garbage:
            continue
        if m.topic == keys.state:
            st: HandState = decode(m)
            state_t.append(m.log_time)
            for name, q in zip(st.names, st.position, strict=True):
                measured.setdefault(name, []).append((m.log_time, q))
        elif m.topic == keys.setpoint:
            sp: JointSetpoint = decode(m)
            for name, q in zip(sp.names, sp.position, strict=True):
                reference.setdefault(name, []).append((m.log_time, q))
        elif m.topic == keys.model:
            info: HandInfo = decode(m)
            actuated = list(info.actuated)
    if start is None or (not measured and not reference):
        raise LogError(f"no state or set-point of hand {hand!r} in {', '.join(map(str, paths))}")
    names = list(joints) if joints else (actuated or list(reference) or list(measured))
    names = [n for n in names if n in measured or n in reference]
    if not names:
        raise LogError(f"none of the joints {list(joints or [])} was recorded for hand {hand!r}")
    goals = recorded_goals(paths, hand, space=space)

    dpi = 100
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi)
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(names), 1, sharex=True, squeeze=False)[:, 0]
    t0 = start
    for ax, name in zip(axes, names, strict=True):
        for g in goals:
            a, b = (g.first_ns - t0) / 1e9, (g.end_ns - t0) / 1e9
            ax.axvspan(a, max(b, a + 1e-3), color=_goal_color(g.status), alpha=0.15, lw=0)
            for t, _phase in g.phases[1:]:
                ax.axvline((t - t0) / 1e9, color=_goal_color(g.status), lw=0.6, ls=":")
        if name in measured:
            xs, ys = zip(*measured[name], strict=True)
            ax.plot([(x - t0) / 1e9 for x in xs], ys, color="tab:blue", lw=1.0, label="measured")
        if name in reference:
            xs, ys = zip(*reference[name], strict=True)
            ax.step([(x - t0) / 1e9 for x in xs], ys, where="post", color="tab:red", lw=1.0, ls="--",
                    label="set-point")
        ax.set_ylabel(name, rotation=0, ha="right", va="center", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=7, ncols=2)
    if goals:
        top = axes[0]
        for g in goals:
            label = f"{g.goal_id[:8]} {g.status or 'running'}"
            top.annotate(label, ((g.first_ns - t0) / 1e9, 1.0), xycoords=("data", "axes fraction"),
                         fontsize=6, va="bottom", color=_goal_color(g.status), annotation_clip=False)
    axes[-1].set_xlabel("time since log start [s]")
    fig.suptitle(f"hand {hand}: set-point vs measured ({', '.join(p.name for p in paths)})", fontsize=9)
    out = Path(output)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, format="png")  # no bbox_inches: the PNG is exactly width x height
    return out
