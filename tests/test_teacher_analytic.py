"""The analytic teacher on hand-built scenes, its driver models, the registry, and the
agreement measure and CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cotdrive_jax.data.tasks import LATERAL, get_task
from cotdrive_jax.data.tracks import AgentType
from cotdrive_jax.text import dialogue
from cotdrive_jax.text import driver_models as dm
from cotdrive_jax.text.agreement import agreement
from cotdrive_jax.text.agreement import main as agreement_main
from cotdrive_jax.text.facts import scene_facts
from cotdrive_jax.text.facts_text import describe
from cotdrive_jax.text.teachers import Teacher, get_teacher
from cotdrive_jax.text.teachers.analytic import AnalyticTeacher
from cotdrive_jax.text.teachers.analytic_answers import answers
from cotdrive_jax.text.teachers.analytic_reasoning import reason
from tests import text_scenes as ts
from tests.window_fixtures import small_task, write_prepared

HIGHWAY = get_task("highway")
URBAN = get_task("urban")


@pytest.fixture(scope="module")
def teacher():
    return get_teacher("analytic")


def _annotate(teacher, window, task=HIGHWAY, **kw):
    return teacher.annotate(scene_facts(window, task), **kw)


def test_obvious_cut_in_is_high_risk_and_brakes(teacher):
    result = _annotate(teacher, ts.cut_in(HIGHWAY))
    assert dialogue.annotation_risk(result.annotation) == "high"
    assert "cutting in" in result.annotation
    assert "car #1" in result.answers["risk"] and "high: TTC" in result.answers["risk"]
    r = reason(scene_facts(ts.cut_in(HIGHWAY), HIGHWAY))
    assert r.leader is not None and r.leader.slot == 1 and r.leader.cut_in
    assert r.accel_idm < -1.0  # IDM brakes for the car cutting in


@pytest.mark.parametrize("y", [3.0, 0.0])
def test_cut_in_from_alongside_is_high_risk(teacher, y):
    # Bumpers overlap, so there is no gap ahead to close: the risk is the sideways one.
    w = ts.window(HIGHWAY, ts.Agent(speed=27.0), [ts.Agent(x=-2.6, y=y, speed=27.0, vx=0.8)])
    f = scene_facts(w, HIGHWAY)
    n = f.neighbours[0]
    assert n.relation == "alongside" and n.cut_in
    assert n.ttc == pytest.approx((2.6 - 1.8) / 0.8, abs=0.05)  # clearance / drift
    assert dialogue.annotation_risk(teacher.annotate(f).annotation) == "high"


def test_empty_road_is_low_risk_and_says_so(teacher):
    result = _annotate(teacher, ts.empty_highway(HIGHWAY))
    assert dialogue.annotation_risk(result.annotation) == "low"
    assert dialogue.annotation_maneuver(result.annotation) == ("keep", "keep")
    assert "no other road users within 60 m" in result.annotation
    assert "No other road users" in result.answers["background"]
    assert "free road" in result.answers["interaction"]
    future = dialogue.annotation_future(result.annotation)
    assert [p[0] for p in future] == [1, 2, 3, 4, 5]
    assert all(abs(x) < 0.05 for _, x, _ in future)
    assert future[0][2] == pytest.approx(28.0, abs=0.5)  # cruising at 28 m/s


@pytest.mark.parametrize("scene,side", [(ts.lane_change_left, "left"),
                                        (ts.lane_change_right, "right")])
def test_clear_lane_change_history_predicts_that_side(scene, side):
    # The scenes drift at 0.5 m/s; the fitted default lane_cue_mps (0.8, NGSIM noise)
    # takes that as a lane change only with a MOBIL incentive, so the cue is set below it.
    teacher = get_teacher("analytic", lane_cue_mps=0.4)
    result = _annotate(teacher, scene(HIGHWAY))
    assert dialogue.annotation_maneuver(result.annotation)[0] == side
    x_end = dialogue.annotation_future(result.annotation)[-1][1]
    assert (x_end < -1.0) if side == "left" else (x_end > 1.0)  # it moves that way
    assert abs(x_end) <= 3.6  # about one lane, not more
    assert f"toward the {side} lane" in result.answers["prediction"]


def test_a_lane_change_seen_in_the_history_counts(teacher):
    w = ts.empty_highway(HIGHWAY)
    w["hist"][0, :6, 5] = 1.0  # it was one lane to the right: it moved left
    result = _annotate(teacher, w)
    assert dialogue.annotation_maneuver(result.annotation)[0] == "left"
    assert "changed to the left lane 2.0 s ago" in result.answers["prediction"]


def test_braking_behind_a_slow_leader_decelerates(teacher):
    result = _annotate(teacher, ts.braking_behind_slow_leader(HIGHWAY))
    assert dialogue.annotation_maneuver(result.annotation) == ("keep", "decelerate")
    ys = [y for _, _, y in dialogue.annotation_future(result.annotation)]
    assert all(b >= a for a, b in zip(ys, ys[1:], strict=False))  # never reverses
    assert ys[-1] < 25.0 + 12.0 * 5  # stays behind where the leader will be


def test_urban_turn_and_yielding(teacher):
    turning = ts.window(URBAN, ts.Agent(speed=6.0, yaw_rate=math.radians(20.0)))
    result = _annotate(teacher, turning, URBAN)
    assert dialogue.annotation_maneuver(result.annotation)[0] == "left"
    x3 = dialogue.annotation_future(result.annotation)[-1][1]
    assert x3 < -1.0  # a left turn moves to -x
    # A car coming the other way, about to meet the turning path: a slowing target yields.
    oncoming = ts.Agent(x=-3.0, y=22.0, speed=10.0, accel=0.0)
    w = ts.window(URBAN, ts.Agent(speed=6.0, accel=-0.5, yaw_rate=math.radians(20.0)),
                  [oncoming])
    w["hist"][1, :, 2] = math.pi  # heading against the target
    w["hist"][1, :, 1] = 22.0 + 10.0 * np.arange(URBAN.hist_steps)[::-1] * URBAN.dt
    r = reason(scene_facts(w, URBAN))
    assert r.conflict is not None and r.conflict.direction == "oncoming"
    assert r.yields and r.longitudinal == "decelerate"
    assert "must yield" in _annotate(teacher, w, URBAN).answers["interaction"]


def test_pedestrian_and_unknown_types_are_handled(teacher):
    ped = ts.Agent(speed=1.4, type=int(AgentType.PEDESTRIAN), size=(0.5, 0.5))
    w = ts.window(URBAN, ped, [ts.Agent(x=1.0, y=4.0, speed=1.2, type=int(AgentType.UNKNOWN))])
    result = _annotate(teacher, w, URBAN)
    assert "target pedestrian" in result.annotation and "unknown #1" in result.annotation


def test_answers_are_deterministic_and_reference_numbers(teacher):
    w = ts.cut_in(HIGHWAY)
    a = _annotate(teacher, w)
    b = AnalyticTeacher().annotate(scene_facts(ts.cut_in(HIGHWAY), HIGHWAY))
    assert a.messages == b.messages and a.annotation == b.annotation
    assert "m/s^2" in a.answers["interaction"] and "MOBIL left" in a.answers["interaction"]
    assert "TTC" in a.answers["risk"] and "ratio" in a.answers["prediction"]
    words = len(a.annotation.split())
    assert 40 <= words <= 130, words


def test_no_cot_variant_skips_the_interaction_reasoning(teacher):
    # One pass over the target's own motion: the same layout, but the cut-in that the
    # interaction step finds is missed, and headway / urgency are not assessed.
    f = scene_facts(ts.cut_in(HIGHWAY), HIGHWAY)
    direct, cot = teacher.annotate(f, cot=False), teacher.annotate(f)
    assert list(direct.answers) == [dialogue.DIRECT]
    d, c = dialogue.parse_annotation(direct.annotation), dialogue.parse_annotation(cot.annotation)
    assert "cutting in" in c["Interaction"] and "cutting in" not in d["Interaction"]
    assert "THW" in c["Risk"] and "THW" not in d["Risk"]
    assert dialogue.annotation_risk(direct.annotation) == "high"  # TTC alone says so here
    empty = scene_facts(ts.empty_highway(HIGHWAY), HIGHWAY)
    assert dialogue.annotation_risk(teacher.annotate(empty, cot=False).annotation) == "low"


def test_registry_and_annotate_many(teacher):
    assert isinstance(teacher, Teacher) and teacher.name == "analytic"
    assert teacher.version.startswith("analytic-") and dialogue.PROMPT_VERSION in teacher.version
    facts = [scene_facts(s(HIGHWAY), HIGHWAY) for s in (ts.cut_in, ts.empty_highway)]
    got = dict(teacher.annotate_many(facts))
    assert sorted(got) == [0, 1] and got[1].annotation == teacher.annotate(facts[1]).annotation
    assert get_teacher("analytic", lane_cue_mps=0.3).params.lane_cue_mps == 0.3
    with pytest.raises(ValueError, match="unknown analytic teacher options \\['cue'\\]"):
        get_teacher("analytic", cue=1)
    with pytest.raises(ValueError, match="unknown teacher 'oracle'"):
        get_teacher("oracle")


# --- driver models -----------------------------------------------------------------------


def test_idm_and_acc():
    p = dm.IDMParams()
    assert dm.idm_acceleration(v=30.0, v0=30.0) == pytest.approx(0.0)
    assert dm.idm_acceleration(v=0.0, v0=30.0) == pytest.approx(p.a_max)
    # Equilibrium gap at a speed: s* / sqrt(1 - (v/v0)^4) gives zero acceleration.
    v, v0 = 20.0, 30.0
    s_eq = (p.s0 + v * p.headway_s) / math.sqrt(1 - (v / v0) ** 4)
    assert dm.idm_acceleration(v=v, v0=v0, gap=s_eq, dv=0.0) == pytest.approx(0.0, abs=1e-9)
    # IDM over-brakes for a closing leader that is still far enough; CAH tempers it.
    idm = float(dm.idm_acceleration(v=27.5, v0=29.0, gap=19.5, dv=3.9))
    acc = float(dm.acc_acceleration(v=27.5, v0=29.0, gap=19.5, v_lead=23.6, a_lead=0.0))
    assert idm < -10 and -4 < acc < -1
    speeds, dists = dm.idm_rollout(v=20.0, a0=-2.0, v0=22.0, gap=10.0, v_lead=0.0, dt=0.2,
                                   steps=40)
    assert speeds.min() >= 0 and np.all(np.diff(dists) >= 0) and dists[-1] < 10.0


def test_mobil_gap_acceptance_ttc_thw_urgency():
    _, safe, change = dm.mobil(own_gain=1.0, new_follower_gain=-0.5, old_follower_gain=0.0,
                               new_follower_accel=-1.0, to_right=False)
    assert safe and change
    _, safe, change = dm.mobil(own_gain=3.0, new_follower_gain=-5.0, old_follower_gain=0.0,
                               new_follower_accel=-5.0, to_right=True)
    assert not safe and not change
    ok, lead_ok, lag_ok = dm.accept_gap(lead_gap=30.0, lag_gap=5.0, speed=25.0,
                                        lag_closing=3.0)
    assert lead_ok and not lag_ok and not ok
    assert dm.time_to_collision(gap=20.0, closing_speed=-1.0) == math.inf
    assert dm.time_to_collision(gap=20.0, closing_speed=4.0) == 5.0
    assert dm.time_headway(gap=25.0, speed=25.0) == 1.0
    assert dm.risk_from_thresholds(ttc_s=2.0, thw_s=math.inf) == 2
    assert dm.risk_from_thresholds(ttc_s=math.inf, thw_s=1.5) == 1
    near = dm.urgency(type_weight=1.0, distance_m=5.0, ttc_s=math.inf)
    far = dm.urgency(type_weight=1.0, distance_m=50.0, ttc_s=math.inf)
    assert near > far and dm.urgency(type_weight=0.55, distance_m=5.0, ttc_s=math.inf) < near
    assert dm.scene_urgency([0.5, 0.5]) == pytest.approx(0.75)
    assert dm.scene_urgency([0.5]) == 0.5 and dm.scene_urgency([]) == 0.0
    assert dm.pair_weight("pedestrian", "pedestrian") < dm.pair_weight("car", "pedestrian")


def test_motion_models():
    t = np.linspace(0, 6, 61)
    x = dm.min_jerk_lateral(t, distance=3.5, duration=4.0, v0=0.5)
    assert x[0] == 0 and x[-1] == pytest.approx(3.5)
    assert (x[1] - x[0]) / 0.1 == pytest.approx(0.5, abs=0.05)  # starts at its speed
    assert np.all(np.abs(np.diff(x[t >= 4.0])) < 1e-9)  # at rest after the change
    xs, ys = dm.along_turn(np.arange(1, 7) * 3.0, yaw_rate=math.radians(30), yaw_tau_s=np.inf,
                           dt=0.5)
    assert xs[-1] < 0 and ys[-1] > 0 and np.hypot(xs[-1], ys[-1]) < 18.0  # a left arc


# --- agreement ---------------------------------------------------------------------------


def test_agreement_numbers():
    true = [0, 0, 0, 0, 1, 1, 2, 2]
    pred = [0, 0, 0, 1, 1, 0, 2, 2]
    a = agreement(true=true, pred=pred, classes=LATERAL)
    assert a.confusion.tolist() == [[3, 1, 0], [1, 1, 0], [0, 0, 2]]
    assert a.accuracy == 0.75 and a.balanced_accuracy == pytest.approx((0.75 + 0.5 + 1) / 3)
    po, pe = 0.75, (4 * 4 + 2 * 2 + 2 * 2) / 64
    assert a.kappa == pytest.approx((po - pe) / (1 - pe))
    assert a.majority_class == "keep" and a.majority_accuracy == 0.5
    assert a.chance_accuracy == pytest.approx(0.25 + 0.0625 + 0.0625)
    assert agreement(true=true, pred=true, classes=LATERAL).kappa == 1.0
    only_keep = agreement(true=[0, 0, 1], pred=[0, 0, 0], classes=LATERAL)
    assert only_keep.recall[2] is None and only_keep.chance_balanced_accuracy == 0.5
    with pytest.raises(ValueError, match="outside 0..2"):
        agreement(true=[0, 3], pred=[0, 1], classes=LATERAL)


def test_agreement_cli(tmp_path, capsys):
    task = small_task("highway")
    write_prepared(tmp_path / "w", task, {"train": 2, "val": 2, "test": 15})
    out = tmp_path / "report.json"
    assert agreement_main(["--windows", str(tmp_path / "w"), "--split", "test",
                           "--limit", "10", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "lateral" in text and "kappa" in text and "annotations/s" in text
    report = json.loads(out.read_text())
    assert report["windows"] == 10 and report["lateral"]["n"] == 10
    assert set(report["future_rmse_m"]) == {"1s"}  # 8 future steps at 5 Hz: 1.6 s


def test_worked_examples_are_the_teachers_own_answers():
    """The prompts' worked examples stay in step with the reasoner's wording."""
    facts = scene_facts(ts.worked_example(HIGHWAY), HIGHWAY)
    replies = answers(facts, reason(facts))
    for step, spec in dialogue.prompts().steps.items():
        assert spec.example_answer == replies[step], step


def test_worked_examples_show_the_facts_as_the_prompts_render_them():
    import string
    import tomllib

    blocks = describe(scene_facts(ts.worked_example(HIGHWAY), HIGHWAY))
    for path in sorted(dialogue.PROMPTS_DIR.glob("*.toml")):
        spec = tomllib.loads(path.read_text())
        if "example_facts" in spec:
            rendered = string.Template(spec["facts"]).safe_substitute(blocks).strip()
            assert spec["example_facts"].strip() == rendered, path.name
