"""The analytic teacher's answers: the text of each dialogue step from its `Reasoning`.

`answers(facts, reasoning, params)` -> {background, interaction, risk, prediction, and
the direct (no-CoT) answer}, keyed as dialogue's steps; `annotation_text` is the final
annotation in the fixed layout of dialogue.ANNOTATION_FIELDS. Numbers are printed with
the rule that produced them, so an annotation can be checked against the scene. Same
reasoning -> byte-identical text.
"""

from __future__ import annotations

import math

from cotdrive_jax.text.dialogue import DIRECT
from cotdrive_jax.text.fact_types import NeighbourFacts, SceneFacts
from cotdrive_jax.text.facts import LANE_WIDTH_M
from cotdrive_jax.text.facts_text import agent_name, count_text, traffic_level, type_text
from cotdrive_jax.text.map_facts import describe_map
from cotdrive_jax.text.teachers.analytic_lanes import LaneOption
from cotdrive_jax.text.teachers.analytic_params import DEFAULT_PARAMS, AnalyticParams
from cotdrive_jax.text.teachers.analytic_reasoning import (
    URGENCY_HIGH,
    URGENCY_MEDIUM,
    Reasoning,
)

MAX_LISTED = 6  # agents named in an answer's lists (most urgent first); the rest counted


def _f(v: float, nd: int = 1) -> str:
    out = f"{v:.{nd}f}"
    return out[1:] if out.startswith("-") and float(out) == 0 else out


def _sg(v: float, nd: int = 2) -> str:
    out = f"{v:+.{nd}f}"
    return "+" + out[1:] if float(out) == 0 else out


def _name(n: NeighbourFacts | None) -> str:
    return "nobody" if n is None else agent_name(n)


def _plural(k: int, word: str) -> str:
    return f"{k} {word}{'' if k == 1 else 's'}"


def _counts(facts: SceneFacts) -> str:
    return ", ".join(count_text(k, name) for name, k in facts.type_counts.items())


def _place(facts: SceneFacts, n: NeighbourFacts) -> str:
    """Where an agent is: its lane on a highway; side and heading in a city."""
    if facts.road == "highway":
        return n.lane
    side = "left" if n.x < 0 else "right"
    return f"{n.relation} on the {side}, {n.direction}"


def _ranked(facts: SceneFacts, r: Reasoning) -> list[NeighbourFacts]:
    by_slot = {n.slot: n for n in facts.neighbours}
    return [by_slot[slot] for slot, _ in r.urgency]


def _background(facts: SceneFacts, r: Reasoning) -> str:
    t = facts.target
    lines = [f"- the target, {type_text(t.type)}: {_f(t.speed, 2)} m/s, heading "
             f"{_sg(t.heading_deg, 1)} deg, acceleration {_sg(t.accel_mean)} m/s^2, lateral "
             f"speed {_sg(t.vx)} m/s."]
    shown = facts.neighbours[:MAX_LISTED * 2]
    for n in shown:
        where = ("alongside" if n.relation == "alongside" else f"{_f(abs(n.y))} m {n.relation}")
        side = (f"{_f(abs(n.x))} m {'right' if n.x > 0 else 'left'}" if abs(n.x) >= 0.05
                else "centred")
        lines.append(f"- {agent_name(n)}: {n.lane}, {where}, {side}; {_f(n.speed, 2)} m/s, "
                     f"{n.direction}.")
    if len(facts.neighbours) > len(shown):
        lines.append(f"- and {len(facts.neighbours) - len(shown)} more, farther away.")
    if not facts.neighbours:
        lines.append(f"- no other road users within sensing range ({_f(facts.sensing_m, 0)} m).")
    nb = facts.neighbours
    if nb:
        mean = sum(n.speed for n in nb) / len(nb)
        stats = (f"{_plural(len(nb), 'other road user')} ({_counts(facts)}) within "
                 f"{_f(facts.sensing_m, 0)} m; density {_f(facts.density)} {facts.density_unit}"
                 f": {traffic_level(facts)} traffic. Their speeds {_f(min(n.speed for n in nb))}"
                 f"-{_f(max(n.speed for n in nb))} m/s, mean {_f(mean)}; the target is "
                 f"{_f(abs(t.speed - mean))} m/s {'faster' if t.speed >= mean else 'slower'}.")
    else:
        stats = (f"No other road users within {_f(facts.sensing_m, 0)} m; density "
                 f"{_f(facts.density)} {facts.density_unit}: the target drives alone.")
    if facts.road == "highway":
        lanes = (f"lane ids known, lanes in use: {facts.lanes_left} to the left and "
                 f"{facts.lanes_right} to the right of the target's" if facts.lane_known
                 else f"lanes inferred from {LANE_WIDTH_M} m lane widths")
        road = f"Highway, one direction of travel; {lanes}."
        if r.road_map is not None:
            road += f" Map (lanelet network): {describe_map(r.road_map)}."
    else:
        road = ("Urban road network with junctions; lanes unknown, so lanes and paths are "
                "judged from lateral offsets and headings.")
    return "[Agents]\n" + "\n".join(lines) + f"\n[Statistics]\n{stats}\n[Road]\n{road}"


def _leader_text(facts: SceneFacts, r: Reasoning) -> str:
    t = facts.target
    ld = r.leader
    if ld is None:
        where = "in the target's lane" if facts.road == "highway" else "in the target's path"
        return (f"No leader {where} within {_f(facts.sensing_m, 0)} m: free road. IDM gives "
                f"{_sg(r.accel_idm)} m/s^2 toward the desired {_f(r.desired_speed)} m/s.")
    how = "cutting in" if ld.cut_in else "in the target's lane" if facts.road == "highway" \
        else "in the target's path"
    dv = ld.vy - t.speed
    verdict = ("the leader constrains the target" if r.accel_idm < -0.3 else
               "a comfortable following distance" if r.accel_idm < 0.3 else
               "room to speed up")
    return (f"{agent_name(ld)} {how}, gap {_f(ld.gap)} m, {_f(abs(dv))} m/s "
            f"{'slower' if dv < 0 else 'faster'}. IDM (desired {_f(r.desired_speed)} m/s) gives "
            f"{_sg(r.accel_idm)} m/s^2: {verdict}.")


def _other_verdict(facts: SceneFacts, r: Reasoning, n: NeighbourFacts) -> str:
    if n.cut_in:
        return "cutting in, becomes the leader" if n is r.leader else "cutting in"
    if n is r.leader:
        return "the leader"
    if r.conflict is not None and n is r.conflict:
        return f"meets the target's path in {_f(r.conflict_s)} s"
    if n.ttc is not None and n.relation == "behind":
        return f"closing from behind, TTC {_f(n.ttc)} s"
    if n.ttc is not None:
        return f"on a collision course, TTC {_f(n.ttc)} s"
    adjacent = n.lane_delta in (-1, 1)
    if n.relation == "alongside":
        return "alongside: blocks a change to its side" if adjacent else "alongside, no conflict"
    if adjacent and n.closing > 0.5:
        return ("slower, the target passes it" if n.relation == "ahead"
                else "faster, coming up beside the target")
    if n.closing > 0.5:
        return ("closing, in another lane" if facts.road == "highway"
                else "approaching, paths do not meet")
    return "no conflict"


def _others_text(facts: SceneFacts, r: Reasoning) -> str:
    ranked = [n for n in _ranked(facts, r) if n is not r.leader or n.cut_in]
    if not ranked:
        return ("No other road users." if not facts.neighbours
                else "No other agent interacts with the target.")
    lines = []
    for n in ranked[:MAX_LISTED]:
        gap = "alongside" if n.relation == "alongside" else f"{_f(n.gap)} m {n.relation}"
        lines.append(f"- {agent_name(n)}, {_place(facts, n)}, {gap}, relative speed "
                     f"{_sg(n.rel_speed, 1)}"
                     f" m/s, drift {_sg(n.drift)} m/s: {_other_verdict(facts, r, n)}.")
    if len(ranked) > MAX_LISTED:
        lines.append(f"- {len(ranked) - MAX_LISTED} more with lower urgency: no conflict.")
    return "\n".join(lines)


def _option_text(o: LaneOption, p: AnalyticParams) -> str:
    if not o.seen and p.require_lane_evidence:
        return f"{o.side} lane: none seen in use, not considered"
    follower = (f"new follower {_sg(o.follower_after, 1)} m/s^2" if o.follower is not None
                else "no new follower")
    safety = ("safe" if o.safe else "unsafe") + f" ({follower})"
    gaps = (f"gaps lead {_f(o.lead_gap) if math.isfinite(o.lead_gap) else 'open'} / lag "
            f"{_f(o.lag_gap) if math.isfinite(o.lag_gap) else 'open'} m "
            f"{'accepted' if o.gap_ok else 'too short'}")
    return f"MOBIL {o.side}: incentive {_sg(o.incentive)} m/s^2, {safety}, {gaps}"


def _intent_text(facts: SceneFacts, r: Reasoning, p: AnalyticParams) -> str:
    t = facts.target
    if facts.road == "highway":
        if t.lane_change and t.lane_change_ago_s is not None:
            seen = f"changed to the {t.lane_change} lane {_f(t.lane_change_ago_s)} s ago"
        elif t.lane_change:  # lane ids unknown: inferred from the shift, time unknown
            seen = (f"moved {_sg(t.lateral_shift)} m, more than half a lane: a change to "
                    f"the {t.lane_change} lane (lane ids unknown, its time unknown)")
        else:
            seen = "no lane change in the history"
        head = f"History: {seen}; lateral speed {_sg(t.vx)} m/s (+ right)."
        return head + " " + "; ".join(_option_text(o, p) for o in r.options) + "."
    turn = (f"turning {t.turn_cue}" if t.turn_cue else "no turn under way")
    head = (f"History: yaw rate {_sg(t.yaw_rate_deg_s, 1)} deg/s, heading change "
            f"{_sg(t.heading_change_deg, 1)} deg: {turn}.")
    if t.turn_cue is None:
        return head + " No gap is needed for a turn."
    if r.conflict is None:
        return head + " Gap acceptance: no agent meets the target's turning path."
    committed = "is committed" if t.accel_mean >= p.committed_mps2 else "may go"
    verdict = (f"below the critical {_f(p.yield_ttc_s)} s: the target must yield" if r.yields
               else f"the target {committed}")
    return (head + f" Gap acceptance: {agent_name(r.conflict)} meets the turning path in "
            f"{_f(r.conflict_s)} s, {verdict}.")


def _interaction(facts: SceneFacts, r: Reasoning, p: AnalyticParams) -> str:
    return (f"[Leader]\n{_leader_text(facts, r)}\n[Others]\n{_others_text(facts, r)}\n"
            f"[Intent]\n{_intent_text(facts, r, p)}")


def _risk_why(facts: SceneFacts, r: Reasoning) -> str:
    ttc = r.min_ttc[1] if r.min_ttc else math.inf
    thw = r.min_thw[1] if r.min_thw else math.inf
    u = r.scene_urgency
    rules = {"high": [(ttc < 3, f"TTC {_f(ttc)} s < 3 s"), (thw < 1, f"THW {_f(thw, 2)} s < 1 s"),
                      (u >= URGENCY_HIGH, f"urgency {_f(u, 2)} >= {URGENCY_HIGH}")],
             "medium": [(ttc < 6, f"TTC {_f(ttc)} s < 6 s"), (thw < 2, f"THW {_f(thw, 2)} s < 2 s"),
                        (u >= URGENCY_MEDIUM, f"urgency {_f(u, 2)} >= {URGENCY_MEDIUM}")]}
    if r.risk in rules:
        return " and ".join(text for hit, text in rules[r.risk] if hit)
    return (f"no TTC below 6 s, no THW below 2 s, urgency {_f(u, 2)} < {URGENCY_MEDIUM}")


def _risk_answer(facts: SceneFacts, r: Reasoning) -> str:
    by_slot = {n.slot: n for n in facts.neighbours}
    parts = []
    if r.min_ttc:
        n = by_slot[r.min_ttc[0]]
        parts.append(f"Minimum TTC {_f(r.min_ttc[1])} s with {agent_name(n)} (closing "
                     f"{_f(max(n.closing, 0.0))} m/s at {_f(n.gap)} m).")
    else:
        parts.append("No agent is closing in the target's path: no finite TTC.")
    if r.min_thw:
        n = by_slot[r.min_thw[0]]
        who = "the target behind it" if n.relation == "ahead" else f"{agent_name(n)} behind"
        parts.append(f"Minimum THW {_f(r.min_thw[1], 2)} s ({who}).")
    else:
        parts.append("No car-following headway in the target's path.")
    top = [(by_slot[s], u) for s, u in r.urgency[:MAX_LISTED]]
    if top:
        urg = (", ".join(f"{agent_name(n)} {_f(u, 2)}" for n, u in top)
               + f"; combined over {_plural(len(r.urgency), 'agent')}: {_f(r.scene_urgency, 2)}.")
    else:
        urg = "No agents: urgency 0.00."
    return (f"[Collision]\n{' '.join(parts)}\n[Urgency]\n{urg}\n[Level]\n"
            f"{r.risk}: {_risk_why(facts, r)}.")


def _lateral_why(facts: SceneFacts, r: Reasoning, p: AnalyticParams) -> str:
    t = facts.target
    if r.lateral_why == "lane change seen" and t.lane_change_ago_s is not None:
        return (f"{r.lateral}: the target changed to the {t.lane_change} lane "
                f"{_f(t.lane_change_ago_s)} s ago, within the 4 s window")
    if r.lateral_why == "lane change seen":  # lane ids unknown: its time is unknown too
        return (f"{r.lateral}: the target moved {_sg(t.lateral_shift)} m over its "
                f"{_f(t.history_s)} s history, more than half a lane: a change to the "
                f"{t.lane_change} lane (lane ids unknown)"
                f"{', within the 4 s window' if t.history_s <= 4.0 else ''}")
    if r.lateral_why in ("lateral drift", "slight drift, plausible"):
        strength = "" if r.lateral_why == "lateral drift" else " (slight, and MOBIL finds it safe)"
        return (f"{r.lateral}: lateral speed {_sg(t.vx)} m/s toward the {r.lateral} "
                f"lane{strength}, a lane change under way")
    if r.lateral_why == "merging" and r.road_map is not None:
        m = r.road_map
        need = ("it is on an on-ramp" if m.on_ramp else "its lane ends ahead"
                if m.lane_ends_m is not None else "its lane is an auxiliary lane")
        return (f"{r.lateral}: {need} (map), and its lateral speed {_sg(t.vx)} m/s toward "
                f"the {r.lateral} shows the merge under way")
    if r.lateral_why == "no lane":
        return (f"keep: lateral speed {_sg(t.vx)} m/s, but the map has no lane to the "
                f"{'right' if t.vx > 0 else 'left'} of the target's: drift within the lane")
    if r.lateral_why == "mobil":
        o = r.options[0] if r.lateral == "left" else r.options[1]
        return (f"{r.lateral}: no drift yet, but MOBIL's incentive {_sg(o.incentive)} m/s^2 "
                f"is strong and the change safe")
    if r.lateral_why == "turn":
        return (f"{r.lateral}: the yaw rate {_sg(t.yaw_rate_deg_s, 1)} deg/s, fading, turns "
                f"the target {_sg(r.turn_deg, 0)} deg over {max(facts.horizons_s)} s (> 30)")
    if facts.road == "highway":
        return (f"keep: lateral speed {_sg(t.vx)} m/s, no lane change seen, and no lane "
                f"offers a strong enough safe incentive")
    return (f"keep: the yaw rate {_sg(t.yaw_rate_deg_s, 1)} deg/s turns the target only "
            f"{_sg(r.turn_deg, 0)} deg over {max(facts.horizons_s)} s (within 30)")


def _longitudinal_why(facts: SceneFacts, r: Reasoning) -> str:
    t = facts.target
    behind = (f"behind {agent_name(r.leader)}" if r.leader is not None else "on a free road")
    if r.yields:
        behind = f"yielding to {agent_name(r.conflict)}"
    rule = ("< 0.8" if r.longitudinal == "decelerate" else "> 1.25"
            if r.longitudinal == "accelerate" else "within 0.8-1.25")
    return (f"{r.longitudinal}: IDM {behind}, starting from the observed "
            f"{_sg(t.accel_mean)} m/s^2, gives a mean speed of {_f(r.mean_future_speed)} m/s "
            f"over {max(facts.horizons_s)} s against {_f(t.speed_mean)} m/s in the history: "
            f"ratio {_f(r.ratio, 2)} {rule}")


def _motion_text(facts: SceneFacts, r: Reasoning) -> str:
    if facts.road == "highway":
        lat = ("a minimum-jerk lane change of up to 3.5 m" if r.lateral != "keep" and
               facts.target.lane_change is None else "the lateral drift fading")
        return f"IDM speed profile along the lane, with {lat}"
    return "IDM speed profile along a path whose turn rate fades (CTRA)"


def annotation_text(facts: SceneFacts, r: Reasoning) -> str:
    """The final annotation (fixed layout of dialogue.ANNOTATION_FIELDS)."""
    t = facts.target
    if facts.neighbours:
        who = (f"{_plural(len(facts.neighbours), 'other road user')} ({_counts(facts)}) within "
               f"{_f(facts.sensing_m, 0)} m")
    else:
        who = f"no other road users within {_f(facts.sensing_m, 0)} m"
    scene = (f"{facts.road}, {who}, {traffic_level(facts)} traffic ({_f(facts.density)} "
             f"{facts.density_unit}); target {type_text(t.type)} at {_f(t.speed)} m/s, "
             f"{_sg(t.accel_mean, 1)} m/s^2.")
    if r.road_map is not None:
        scene += f" Map: {describe_map(r.road_map)}."
    if r.leader is not None:
        inter = (f"follows {agent_name(r.leader)}{' (cutting in)' if r.leader.cut_in else ''} "
                 f"at {_f(r.leader.gap)} m, {_sg(r.leader.vy - t.speed, 1)} m/s")
    else:
        inter = "free road ahead"
    extra = [n for n in _ranked(facts, r) if n is not r.leader][:2]
    if r.yields:
        inter += f"; yields to {agent_name(r.conflict)} ({_f(r.conflict_s)} s)"
    for n in extra:
        inter += f"; {agent_name(n)} {_place(facts, n)}: {_other_verdict(facts, r, n)}"
    risk_bits = [f"TTC {_f(r.min_ttc[1])} s ({_name_slot(facts, r.min_ttc[0])})"
                 if r.min_ttc else "no closing TTC"]
    if r.chain_of_thought:  # headway and urgency are the risk step's assessment
        risk_bits += [f"THW {_f(r.min_thw[1], 2)} s" if r.min_thw else "no headway constraint",
                      f"urgency {_f(r.scene_urgency, 2)}"]
    future = "; ".join(f"{h}s ({_f(x)}, {_f(y)})" for h, x, y in r.future)
    what = {"keep": "keeps its lane" if facts.road == "highway" else "goes straight",
            "left": "changes to the left lane" if facts.road == "highway" else "turns left",
            "right": "changes to the right lane" if facts.road == "highway" else "turns right"}
    speed = {"keep": "holds its speed", "decelerate": "slows down", "accelerate": "speeds up"}
    if r.yields:
        because = f"yielding to {agent_name(r.conflict)}"
    elif r.leader is not None:
        because = f"behind {agent_name(r.leader)}"
    else:
        because = "on a free road"
    summary = (f"The target {what[r.lateral]} and {speed[r.longitudinal]} {because} "
               f"(speed ratio {_f(r.ratio, 2)}); risk is {r.risk}.")
    return "\n".join((f"Scene: {scene}", f"Interaction: {inter}.",
                      f"Risk: {r.risk}; {', '.join(risk_bits)}.",
                      f"Maneuver: lateral={r.lateral}, longitudinal={r.longitudinal}",
                      f"Future: {future}", f"Summary: {summary}"))


def _name_slot(facts: SceneFacts, slot: int) -> str:
    return next(agent_name(n) for n in facts.neighbours if n.slot == slot)


def answers(facts: SceneFacts, r: Reasoning, p: AnalyticParams = DEFAULT_PARAMS
            ) -> dict[str, str]:
    """The four steps' answers and the direct (no-CoT) one, keyed as dialogue's steps."""
    annotation = annotation_text(facts, r)
    prediction = (f"[Reasoning]\nLateral: {_lateral_why(facts, r, p)}.\nLongitudinal: "
                  f"{_longitudinal_why(facts, r)}.\nFuture: {_motion_text(facts, r)}.\n"
                  f"[Annotation]\n{annotation}")
    return {"background": _background(facts, r), "interaction": _interaction(facts, r, p),
            "risk": _risk_answer(facts, r), "prediction": prediction, DIRECT: annotation}
