"""Scene facts: geometry, masks, cues, bad input, JSON round trip, no look at the future."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cotdrive_jax.data.tasks import get_task
from cotdrive_jax.data.tracks import AgentType
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.fact_types import SceneFacts
from cotdrive_jax.text.facts import facts_from_split, scene_facts
from cotdrive_jax.text.facts_text import describe
from cotdrive_jax.text.teachers import get_teacher
from tests import text_scenes as ts
from tests.window_fixtures import make_windows, small_task

HIGHWAY = get_task("highway")
URBAN = get_task("urban")


def test_empty_road_says_no_other_road_users():
    f = scene_facts(ts.empty_highway(HIGHWAY), HIGHWAY)
    assert f.neighbours == () and f.road == "highway"
    assert f.target.speed == 28.0 and f.target.lane_change is None and f.target.lane_cue is None
    assert f.density == 1.0  # the target alone in 100 m
    text = describe(f)
    assert "no other road users within sensing range (60 m)" in text["agents"]
    assert "no finite TTC" in text["safety"]
    assert f.horizons_s == (1, 2, 3, 4, 5)


def test_cut_in_geometry():
    f = scene_facts(ts.cut_in(HIGHWAY), HIGHWAY)
    car, behind = f.neighbours
    assert (car.lane, car.relation, car.direction) == ("left lane", "ahead", "same direction")
    assert car.gap == pytest.approx(10.0 - 4.5, abs=0.01)  # bumper to bumper
    assert car.drift == pytest.approx(0.8, abs=0.01) and car.cut_in
    assert car.rel_speed == pytest.approx(-4.0, abs=0.05) and car.closing > 0
    assert car.ttc == pytest.approx(car.gap / car.closing, abs=0.02)
    assert car.thw == pytest.approx(car.gap / 27.0, abs=0.01)
    assert (behind.lane, behind.relation, behind.cut_in) == ("right lane", "behind", False)
    assert behind.ttc is None  # another lane, not cutting in
    assert f.lanes_left == 1 and f.lanes_right == 1
    assert "CUT-IN" in describe(f)["interactions"]


def test_lane_change_cue_and_history():
    f = scene_facts(ts.lane_change_left(HIGHWAY), HIGHWAY)
    assert f.target.lane_cue == "left" and f.target.vx == pytest.approx(-0.5, abs=0.01)
    assert f.target.lateral_shift == pytest.approx(-1.5, abs=0.01)
    assert f.target.lane_change is None  # not across the lane line yet
    # A lane id that changed during the history: offsets count lanes right of the lane
    # at t0, so -1 earlier means the target came from the left: it moved right.
    w = ts.empty_highway(HIGHWAY)
    w["hist"][0, :6, 5] = -1.0
    g = scene_facts(w, HIGHWAY)
    assert g.target.lane_change == "right"
    assert g.target.lane_change_ago_s == pytest.approx((HIGHWAY.hist_steps - 6) * HIGHWAY.dt)
    assert g.lanes_left == 1  # it came from there: the lane exists


def test_urban_turn_cue_and_crossing_conflict():
    target = ts.Agent(speed=6.0, yaw_rate=math.radians(15.0))
    # A pedestrian 8 m ahead, 6 m to the right, walking left across the target's path.
    ped = ts.Agent(x=6.0, y=8.0, speed=1.5, vx=-1.5, type=int(AgentType.PEDESTRIAN),
                   size=(0.5, 0.5))
    ped_window = ts.window(URBAN, target, [ped])
    # its heading: walking toward -x is CCW 90 degrees from the target's forward
    ped_window["hist"][1, :, 2] = math.pi / 2
    f = scene_facts(ped_window, URBAN)
    assert f.road == "urban" and f.horizons_s == (1, 2, 3)
    assert f.target.turn_cue == "left" and f.target.yaw_rate_deg_s == pytest.approx(15, abs=0.1)
    (p,) = f.neighbours
    assert p.type == "pedestrian" and p.direction == "crossing leftward"
    assert p.lane_delta is None and p.ttc is not None and 0 < p.ttc < 8
    assert f.density_unit == "agents within 30 m" and f.density == 1.0


def test_masks_are_obeyed_never_zero_as_data():
    w = ts.cut_in(HIGHWAY)
    # Invalid history steps and an invalid agent slot may hold anything, NaN included.
    w["hist_valid"][1, :4] = False
    w["lane_valid"][1, :4] = False
    w["hist"][1, :4] = np.nan
    w["hist"][5] = np.nan
    w["agent_size"][5] = np.nan
    f = scene_facts(w, HIGHWAY)
    assert [n.slot for n in f.neighbours] == [1, 2]
    assert f.neighbours[0].history_s == pytest.approx((HIGHWAY.hist_steps - 5) * HIGHWAY.dt)
    # Other junk in the same masked places gives the same facts: they are never read.
    other = {k: v.copy() for k, v in w.items()}
    other["hist"][1, :4] = 1e6
    other["hist"][5] = -7.0
    other["agent_size"][5] = 3.0
    assert scene_facts(other, HIGHWAY) == f


def test_facts_never_read_the_future_or_the_labels():
    w = ts.cut_in(HIGHWAY)
    base = scene_facts(w, HIGHWAY)
    changed = dict(w, fut=w["fut"] + 99.0, fut_valid=~w["fut_valid"], lat=np.int8(2),
                   lon=np.int8(1))
    assert scene_facts(changed, HIGHWAY) == base
    history_only = {k: v for k, v in w.items() if k not in ("fut", "fut_valid", "lat", "lon")}
    assert scene_facts(history_only, HIGHWAY) == base


def test_nan_in_a_valid_entry_names_field_feature_agent_and_step():
    w = ts.cut_in(HIGHWAY)
    w["hist"][1, 7, 3] = np.nan
    with pytest.raises(ValueError, match=r"'hist': feature 'speed' of agent 1 at history "
                                         r"step 7 is nan"):
        scene_facts(w, HIGHWAY)
    w = ts.cut_in(HIGHWAY)
    w["agent_size"][2, 0] = np.inf
    with pytest.raises(ValueError, match="'agent_size': agent 2"):
        scene_facts(w, HIGHWAY)


def test_agent_types_unknown_code_is_an_error_unknown_type_is_a_type():
    w = ts.cut_in(HIGHWAY)
    w["agent_type"][1] = 9
    with pytest.raises(ValueError, match="'agent_type': agent 1 has type code 9"):
        scene_facts(w, HIGHWAY)
    w["agent_type"][1] = int(AgentType.UNKNOWN)
    f = scene_facts(w, HIGHWAY)
    assert f.neighbours[0].type == "unknown" and f.neighbours[0].cut_in


def test_bad_windows_name_the_field():
    w = ts.cut_in(HIGHWAY)
    with pytest.raises(ValueError, match="missing fields \\['agent_size'\\]"):
        scene_facts({k: v for k, v in w.items() if k != "agent_size"}, HIGHWAY)
    with pytest.raises(ValueError, match="'hist' has shape .* no leading batch axis"):
        scene_facts(dict(w, hist=w["hist"][None]), HIGHWAY)
    w["agent_valid"][0] = False
    with pytest.raises(ValueError, match="target \\(agent 0\\) is not valid"):
        scene_facts(w, HIGHWAY)
    w = ts.cut_in(HIGHWAY)
    w["hist_valid"][1, -1] = False
    with pytest.raises(ValueError, match="agent 1 is marked valid .* no valid state at t0"):
        scene_facts(w, HIGHWAY)


def test_json_round_trip():
    for w, task in ((ts.cut_in(HIGHWAY), HIGHWAY), (ts.empty_highway(HIGHWAY), HIGHWAY)):
        f = scene_facts(w, task)
        d = json.loads(json.dumps(f.to_dict()))
        assert SceneFacts.from_dict(d) == f


@pytest.mark.parametrize("name", ["highway", "urban"])
def test_facts_from_split_on_random_windows(name):
    task = small_task(name)
    arrays = make_windows(task, 20, seed=3)
    facts = facts_from_split(arrays, task, np.arange(20))
    assert len(facts) == 20
    for i, f in enumerate(facts):
        assert len(f.neighbours) == int(arrays["agent_valid"][i].sum()) - 1
        assert f.agent_id == int(arrays["agent_id"][i])
        assert all(n.distance >= 0 and n.gap >= 0 for n in f.neighbours)
        json.dumps(f.to_dict())


# --- missing values: said in the text, never formatted as numbers (issue 14 item 5) -----


def _all_prompt_text(f: SceneFacts) -> str:
    """Every text a teacher backend is sent for these facts (analytic, openai and local
    all build their user turns with dialogue.step_message) and the student's prompt."""
    steps = (*dialogue.STEPS, dialogue.DIRECT)
    return "\n".join([dialogue.student_prompt(f)]
                     + [dialogue.step_message(s, f)["content"] for s in steps])


def _lane_change_without_lane_ids(task=HIGHWAY):
    """A CommonRoad-like highway window: no lane ids, the target 2.4 m right of where it
    was 3 s ago (more than half a lane: a lane change, at a time nobody knows)."""
    return ts.window(task, ts.Agent(speed=26.0, vx=0.8),
                     [ts.Agent(x=3.5, y=30.0, speed=25.0), ts.Agent(x=0.0, y=-25.0)],
                     lane_known=False)


def test_lane_change_without_lane_ids_has_no_time_and_the_text_says_so():
    # Regression: describe() (and the analytic teacher's answers) formatted
    # lane_change_ago_s, None for a change inferred from geometry, as a number:
    # TypeError: unsupported format string passed to NoneType.__format__.
    w = _lane_change_without_lane_ids()
    assert not w["lane_known"] and not w["lane_valid"].any()
    f = scene_facts(w, HIGHWAY)
    assert not f.lane_known
    assert (f.target.lane_change, f.target.lane_change_ago_s) == ("right", None)
    text = describe(f)
    assert text["history"].startswith("- lane change inferred: to the right (moved more than "
                                      "half a 3.5 m lane; lane ids unknown, so its time is "
                                      "unknown)")
    assert "lane ids unknown" in text["road"]
    prompts = _all_prompt_text(f)
    assert "None" not in prompts and "nan" not in prompts.lower()
    result = get_teacher("analytic").annotate(f)
    assert dialogue.annotation_maneuver(result.annotation)[0] == "right"
    assert "lane ids unknown" in result.answers["interaction"]
    assert "a change to the right lane (lane ids unknown), within the 4 s window" in \
        result.answers["prediction"]
    assert "None" not in "\n".join(result.answers.values())
    direct = get_teacher("analytic").annotate(f, cot=False)
    assert dialogue.annotation_maneuver(direct.annotation)[0] == "right"


def test_lane_ids_flagged_known_but_the_target_lane_missing_count_as_unknown():
    # Offsets count lanes from the target's lane at t0: without it, none means anything.
    w = _lane_change_without_lane_ids()
    flagged = dict(w, lane_known=np.asarray(True))
    assert scene_facts(flagged, HIGHWAY) == scene_facts(w, HIGHWAY)
    partly = dict(flagged, lane_valid=flagged["hist_valid"].copy())
    partly["lane_valid"][0, -1] = False  # the target's own lane unknown at t0
    f = scene_facts(partly, HIGHWAY)
    assert not f.lane_known and f.target.lane_change_ago_s is None
    assert "lane ids unknown" in describe(f)["road"]


def test_unknown_type_and_size_are_said_not_passed_off_as_known():
    unknown = int(AgentType.UNKNOWN)
    w = ts.window(HIGHWAY, ts.Agent(speed=25.0, type=unknown, size=(0.0, 0.0)),
                  [ts.Agent(y=30.0, speed=24.0, type=unknown, size=(0.0, 0.0)),
                   ts.Agent(x=3.5, y=-20.0, speed=26.0, size=(4.2, 0.0))])
    f = scene_facts(w, HIGHWAY)
    t, (a, b) = f.target, f.neighbours
    assert (t.type, t.size_known, t.length, t.width) == ("unknown", False, 4.5, 1.8)
    assert (a.type, a.size_known) == ("unknown", False)
    assert (b.size_known, b.length, b.width) == (False, 4.2, 1.8)  # the known half is kept
    text = describe(f)
    assert text["target"].startswith("Target: road user of unknown type (size unknown, "
                                     "taken as 4.5 x 1.8 m), speed 25.00 m/s")
    assert text["agents"].splitlines()[0].startswith(
        "- unknown #1 (type unknown; size unknown, taken as 4.5 x 1.8 m): same lane")
    assert text["agents"].splitlines()[1].startswith("- car #2 (size unknown, taken as 4.2 x "
                                                     "1.8 m)")
    assert "(1 of unknown type, 1 car)" in text["statistics"]
    result = get_teacher("analytic").annotate(f)
    assert "target road user of unknown type at 25.0 m/s" in result.annotation
    assert "1 of unknown type" in result.answers["background"]
    assert SceneFacts.from_dict(json.loads(json.dumps(f.to_dict()))) == f
    # Known sizes keep their text (and a facts dict without the flag still loads).
    g = scene_facts(ts.cut_in(HIGHWAY), HIGHWAY)
    assert g.target.size_known and "Target: car (4.5 x 1.8 m)" in describe(g)["target"]
    d = g.to_dict()
    for agent in (d["target"], *d["neighbours"]):
        del agent["size_known"]
    assert SceneFacts.from_dict(d) == g


def test_short_history_names_the_span_it_has():
    f = scene_facts(ts.window(URBAN, ts.Agent(speed=6.0, steps=2)), URBAN)  # 2 points
    assert f.target.history_s == 0.5
    text = describe(f)
    assert "over its whole 0.5 s history" in text["history"]
    assert "(mean +0.00 over its whole 0.5 s history)" in text["target"]
    assert "last 1 s" not in text["history"] + text["target"]
    full = describe(scene_facts(ts.window(URBAN, ts.Agent(speed=6.0)), URBAN))
    assert "over the last 1 s" in full["history"] and "(last 1 s mean" in full["target"]
    # A target seen at t0 only (no window of the readers has one; facts still cope).
    g = scene_facts(ts.window(HIGHWAY, ts.Agent(speed=20.0, steps=1)), HIGHWAY)
    assert g.target.history_s == 0.0
    assert "lateral speed +0.00 m/s at t0, no earlier history" in describe(g)["history"]
    dialogue.parse_annotation(get_teacher("analytic").annotate(g).annotation)
