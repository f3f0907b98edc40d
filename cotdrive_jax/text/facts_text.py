"""Scene facts as text: the blocks the prompt templates show, and the names they use.

`describe(facts)` -> {"road", "target", "agents", "statistics", "interactions",
"safety", "history", "horizons"}: text blocks of one window's `SceneFacts` for the
dialogue's templates (text/prompts/*.toml). Missing values are said, not printed as
numbers: unknown lanes, types and sizes, a history shorter than VELOCITY_WINDOW_S (see
text.facts). `agent_name`, `type_text`, `count_text`, `traffic_level` name agents, types
and traffic the same way in the analytic teacher's answers.
"""

from __future__ import annotations

from cotdrive_jax.text.fact_types import AgentFacts, NeighbourFacts, SceneFacts, TargetFacts
from cotdrive_jax.text.facts import LANE_WIDTH_M, VELOCITY_WINDOW_S


def _f(v: float, nd: int = 1) -> str:
    return f"{v:.{nd}f}"


def _sgn(v: float, nd: int = 2) -> str:
    s = f"{v:+.{nd}f}"
    return s.replace("-", "+", 1) if float(s) == 0 else s  # "+0.00", never "-0.00"


def agent_name(n: AgentFacts) -> str:
    return "the target" if n.slot == 0 else f"{n.type} #{n.slot}"


def type_text(type_name: str) -> str:
    """A type as a noun: "car", ..., "road user of unknown type" (AgentType.UNKNOWN)."""
    return "road user of unknown type" if type_name == "unknown" else type_name


def count_text(k: int, type_name: str) -> str:
    """"2 cars", "1 truck", "3 of unknown type"."""
    if type_name == "unknown":
        return f"{k} of unknown type"
    return f"{k} {type_name}{'s' if k > 1 else ''}"


def size_text(n: AgentFacts) -> str:
    """"4.5 x 1.8 m", or what is assumed where the source gives no size."""
    dims = f"{_f(n.length)} x {_f(n.width)} m"
    return dims if n.size_known else f"size unknown, taken as {dims}"


def lane_change_text(t: TargetFacts) -> str | None:
    """The target's lane change in the history, with its time where known; None if none."""
    if t.lane_change is None:
        return None
    if t.lane_change_ago_s is not None:
        return f"lane change seen: to the {t.lane_change}, {_f(t.lane_change_ago_s)} s ago"
    return (f"lane change inferred: to the {t.lane_change} (moved more than half a "
            f"{LANE_WIDTH_M} m lane; lane ids unknown, so its time is unknown)")


def _recent(t: TargetFacts) -> str | None:
    """Where the target's history is shorter than VELOCITY_WINDOW_S, the span its recent
    rates come from ("over its whole 0.5 s history"); None when it is not shorter."""
    if t.history_s >= VELOCITY_WINDOW_S - 1e-6:
        return None
    if t.history_s <= 0:
        return "at t0, no earlier history"
    return f"over its whole {_f(t.history_s)} s history"


def _where(n: NeighbourFacts) -> str:
    along = ("alongside" if n.relation == "alongside"
             else f"{_f(abs(n.y))} m {n.relation}")
    side = f"{_f(abs(n.x))} m {'right' if n.x > 0 else 'left'}" if abs(n.x) >= 0.05 else "centred"
    return f"{n.lane}, {along}, {side}"


def traffic_level(facts: SceneFacts) -> str:
    """light / moderate / dense from the density (thresholds in the background step's
    knowledge)."""
    lo, hi = (2.0, 5.0) if facts.road == "highway" else (3.0, 8.0)
    return "light" if facts.density < lo else "moderate" if facts.density <= hi else "dense"


def describe(facts: SceneFacts) -> dict[str, str]:
    """Text blocks of the facts for the prompt templates: road, target, agents, statistics,
    interactions, safety, history, horizons."""
    t = facts.target
    nb = facts.neighbours
    if facts.lane_known:
        lanes = (f"lane ids known; lanes in use: {facts.lanes_left} to the left, "
                 f"{facts.lanes_right} to the right of the target's")
    else:
        lanes = f"lane ids unknown (inferred from {LANE_WIDTH_M} m lanes where needed)"
    road = (f"Road: {facts.road}, {lanes}; sensing range {_f(facts.sensing_m, 0)} m; "
            f"{_f(facts.history_s)} s of history at {_f(facts.rate_hz, 0)} Hz.")
    recent = _recent(t)
    accel_mean = (f"last 1 s mean {_sgn(t.accel_mean)}" if recent is None
                  else f"mean {_sgn(t.accel_mean)} {recent}")
    target = (f"Target: {type_text(t.type)} ({size_text(t)}), speed {_f(t.speed, 2)} "
              f"m/s (history mean {_f(t.speed_mean, 2)}, range {_f(t.speed_min, 2)}-"
              f"{_f(t.speed_max, 2)}), acceleration {_sgn(t.accel)} m/s^2 ({accel_mean}), "
              f"heading {_sgn(t.heading_deg, 1)} deg, lateral speed "
              f"{_sgn(t.vx)} m/s (+ right).")
    if nb:
        agents = "\n".join(
            f"- {agent_name(n)} ({_body(n)}): {_where(n)}; speed "
            f"{_f(n.speed, 2)} m/s, heading {_sgn(n.heading_deg, 1)} deg, acceleration "
            f"{_sgn(n.accel)} m/s^2; {n.direction}" for n in nb)
        interactions = "\n".join(_interaction_line(n) for n in nb)
    else:
        agents = (f"- none: no other road users within sensing range "
                  f"({_f(facts.sensing_m, 0)} m).")
        interactions = "- none: the target is alone on the road."
    counts = ", ".join(count_text(k, name) for name, k in facts.type_counts.items()) or "none"
    speeds = [n.speed for n in nb]
    spread = (f"; their speeds {_f(min(speeds))}-{_f(max(speeds))} m/s (mean "
              f"{_f(sum(speeds) / len(speeds))})" if speeds else "")
    statistics = (f"Statistics: {len(nb)} other road users ({counts}); density "
                  f"{_f(facts.density)} {facts.density_unit} ({traffic_level(facts)} "
                  f"traffic){spread}.")
    safety_lines = [f"- {agent_name(n)}: " + ", ".join(
        part for part in (f"TTC {_f(n.ttc)} s" if n.ttc is not None else "",
                          f"THW {_f(n.thw, 2)} s" if n.thw is not None else "",
                          f"distance {_f(n.distance)} m") if part)
        for n in nb if n.ttc is not None or n.thw is not None]
    safety = "\n".join(safety_lines) or ("- none: no agent is closing in the target's path "
                                         "(no finite TTC) and none is followed closely.")
    return {"road": road, "target": target, "agents": agents, "statistics": statistics,
            "interactions": interactions, "safety": safety, "history": _history(facts),
            "horizons": ", ".join(f"{h} s" for h in facts.horizons_s)}


def _body(n: NeighbourFacts) -> str:
    return size_text(n) if n.type != "unknown" else f"type unknown; {size_text(n)}"


def _interaction_line(n: NeighbourFacts) -> str:
    closing = (f" (closing {_f(n.closing)} m/s)" if n.closing > 0.05
               else " (opening)" if n.closing < -0.05 else "")
    cut = "; CUT-IN" if n.cut_in else ""
    gap = "overlapping" if n.relation == "alongside" else f"gap {_f(n.gap)} m"
    return (f"- {agent_name(n)}, {n.lane}, {n.relation}: {gap}, relative speed "
            f"{_sgn(n.rel_speed)} m/s{closing}, drift toward the target's lane "
            f"{_sgn(n.drift)} m/s; {n.direction}{cut}")


def _history(facts: SceneFacts) -> str:
    t = facts.target
    lane = lane_change_text(t)
    if lane is None:
        lane = "no lane change seen" if facts.road == "highway" else "lanes unknown"
    cues = [f"lane-change cue: {t.lane_cue}" if t.lane_cue else "",
            f"turn cue: {t.turn_cue}" if t.turn_cue else ""]
    cue = "; ".join(c for c in cues if c) or "no lane-change or turn cue"
    over = "over the last 1 s" if (recent := _recent(t)) is None else recent
    return (f"- {lane}; lateral speed {_sgn(t.vx)} m/s {over}, lateral shift "
            f"{_sgn(t.lateral_shift)} m over {_f(t.history_s)} s (+ right)\n"
            f"- yaw rate {_sgn(t.yaw_rate_deg_s, 1)} deg/s, heading change "
            f"{_sgn(t.heading_change_deg, 1)} deg (+ left); speed {_f(t.speed, 2)} m/s, "
            f"history mean {_f(t.speed_mean, 2)} m/s, acceleration {_sgn(t.accel_mean)} "
            f"m/s^2 {over}\n- {cue}")
