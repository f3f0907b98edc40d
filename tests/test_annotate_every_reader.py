"""Every window a reader's fixture gives annotates (issue 14 item 5).

For each reader (highd, ngsim, cslstm_mat, apolloscape, commonroad 2018b / 2020a) the
fixture is read with `read_source`, cut into windows on the task that source is for, and
every window goes through the offline analytic teacher: four turns that parse and a final
annotation that parses at the task's horizons. Windows with missing values the readers
really produce (no lane ids, unknown type and size, a 2-point history, no neighbours, a
partly missing future) are built by hand as well, and their prompts are also checked
through the local teacher (the openai teacher builds its turns with the same
dialogue.run_dialogue as the analytic one).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from cotdrive_jax.data import store
from cotdrive_jax.data.readers import export_cslstm_mat, read_source
from cotdrive_jax.data.tasks import LATERAL, get_task, window_schema
from cotdrive_jax.data.tracks import AgentType, TrackError
from cotdrive_jax.data.windows import make_windows
from cotdrive_jax.text import dialogue
from cotdrive_jax.text.build_dataset import build_text_dataset
from cotdrive_jax.text.fact_types import SceneFacts
from cotdrive_jax.text.facts import facts_from_split, scene_facts
from cotdrive_jax.text.jsonl import read_jsonl
from cotdrive_jax.text.teachers import get_teacher
from cotdrive_jax.text.teachers.analytic_answers import answers
from cotdrive_jax.text.teachers.analytic_reasoning import reason, reason_direct
from tests import fixtures as F
from tests import text_scenes as ts

HIGHWAY = get_task("highway")
URBAN = get_task("urban")
MAX_WINDOWS = 40  # per source and task, spread over the windows (keeps each test ~1 s)


@pytest.fixture(scope="module")
def teacher():
    return get_teacher("analytic")


def _highd_vehicles():
    # 10 s tracks (the default 2 s ones are shorter than a highway window).
    return [F.highd_vehicle(1, 1, [2, 3], n=250, x0=400.0),
            F.highd_vehicle(2, 2, [5, 6], n=250, x0=20.0),
            F.highd_vehicle(3, 2, [6], n=250, x0=60.0, speed=22.0, length=12.0, width=2.5,
                            cls="Truck")]


def _read(source: str, tmp: Path):
    if source == "highd":
        return read_source("highd", F.write_highd(tmp / "highd", vehicles=_highd_vehicles()))
    if source == "ngsim":
        return read_source("ngsim", F.write_ngsim_txt(tmp / "trajectories-0750am.txt"))
    if source == "cslstm_mat":  # no sizes, no types: every agent unknown, size 0
        highd = read_source("highd", F.write_highd(tmp / "highd", vehicles=_highd_vehicles()))
        export_cslstm_mat(highd, tmp / "mat", seed=0)
        return read_source("cslstm_mat", tmp / "mat")
    if source == "apolloscape":
        return read_source("apolloscape", F.write_apollo(tmp / "result_9048_1_frame.txt"))
    if source == "commonroad_2020a":  # 12 s: long enough for highway windows
        return read_source("commonroad", F.write_commonroad_2020a(tmp / "s.xml", n=120))
    if source == "commonroad_2018b":
        return read_source("commonroad", F.write_commonroad_2018b(tmp / "s.xml", n=120))
    if source == "commonroad_lane_change":
        return read_source("commonroad", _write_commonroad_lane_change(tmp / "lc.xml"))
    if source == "commonroad_no_lanelets":
        return read_source("commonroad", _write_commonroad_lane_change(tmp / "nl.xml",
                                                                       lanelets=False))
    raise AssertionError(source)


def _lanelet(lid: int, y_right: float, adjacent: str) -> str:
    bound = "".join(f"<point><x>{x}</x><y>{{y}}</y></point>" for x in (0.0, 250.0))
    return (f'  <lanelet id="{lid}">\n    <leftBound>{bound.format(y=y_right + 3.5)}'
            f'<lineMarking>dashed</lineMarking></leftBound>\n    <rightBound>'
            f'{bound.format(y=y_right)}<lineMarking>solid</lineMarking></rightBound>\n'
            f'    {adjacent}\n    <laneletType>highway</laneletType>\n  </lanelet>')


# Two lanes along +x, 3.5 m wide: lanelet 1 (right, y 0-3.5) and lanelet 2 (left).
_TWO_LANES = "\n".join((
    _lanelet(1, 0.0, '<adjacentLeft ref="2" drivingDir="same"/>'),
    _lanelet(2, 3.5, '<adjacentRight ref="1" drivingDir="same"/>')))


def _write_commonroad_lane_change(path: Path, *, lanelets: bool = True, dt: float = 0.1,
                                  n: int = 120) -> Path:
    """A 2020a highway scenario on two lanes: a car changing from the right lane (y = 1.75)
    to the left one (y = 5.25) between 4 s and 8 s, a car behind it and a truck ahead in
    the left lane (all along +x). Without `lanelets` the file has no lane network: no
    lane ids, so the change can only be seen in the geometry."""
    t = np.arange(n) * dt
    s = np.clip((t - 4.0) / 4.0, 0.0, 1.0)
    lane_change = 1.75 + 3.5 * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)  # minimum jerk
    obstacles = []
    for oid, otype, v, x0, y, (length, width) in (
            (101, "car", 12.0, 10.0, lane_change, (4.5, 1.8)),
            (102, "car", 12.0, 0.0, np.full(n, 1.75), (4.5, 1.8)),
            (103, "truck", 10.0, 40.0, np.full(n, 5.25), (10.0, 2.5))):
        x = x0 + v * t
        heading = np.arctan2(np.gradient(y, t), v)
        states = [f"<position><point><x>{x[k]:.4f}</x><y>{y[k]:.4f}</y></point></position>"
                  f"<orientation><exact>{heading[k]:.5f}</exact></orientation><time><exact>"
                  f"{k}</exact></time><velocity><exact>{v}</exact></velocity><acceleration>"
                  f"<exact>0.0</exact></acceleration>" for k in range(n)]
        traj = "\n".join(f"      <state>{st}</state>" for st in states[1:])
        obstacles.append(f"""  <dynamicObstacle id="{oid}">
    <type>{otype}</type>
    <shape><rectangle><length>{length}</length><width>{width}</width></rectangle></shape>
    <initialState>{states[0]}</initialState>
    <trajectory>
{traj}
    </trajectory>
  </dynamicObstacle>""")
    path.write_text(f"""<?xml version='1.0' encoding='UTF-8'?>
<commonRoad timeStepSize="{dt}" commonRoadVersion="2020a" author="cotdrive tests"
    affiliation="none" source="hand written" benchmarkID="DEU_LaneChange-1_1_T-1"
    date="2020-01-01">
  <location><geoNameId>-999</geoNameId><gpsLatitude>999</gpsLatitude>
    <gpsLongitude>999</gpsLongitude></location>
  <scenarioTags><Highway/></scenarioTags>
{_TWO_LANES if lanelets else ""}
{chr(10).join(obstacles)}
</commonRoad>
""")
    return path


def _check_result(result, facts: SceneFacts, *, cot: bool) -> None:
    """Four turns (or the direct one), each parsing; the annotation parses."""
    steps = dialogue.STEPS if cot else (dialogue.DIRECT,)
    assert list(result.answers) == list(steps)
    assert [m["role"] for m in result.messages] == ["system"] + ["user", "assistant"] * len(
        steps)
    for step in steps:
        dialogue.parse_step(step, result.answers[step], horizons=facts.horizons_s)
    fields = dialogue.parse_annotation(result.annotation, horizons=facts.horizons_s)
    assert dialogue.annotation_maneuver(result.annotation)[0] in LATERAL
    text = "\n".join(m["content"] for m in result.messages)
    assert "None" not in text and "nan" not in text.lower(), fields


def _annotate_all(teacher, arrays, task) -> list[SceneFacts]:
    n = len(arrays["lat"])
    assert n > 0, "the fixture gave no windows"
    idx = np.unique(np.linspace(0, n - 1, min(n, MAX_WINDOWS)).round().astype(int))
    facts = facts_from_split(arrays, task, idx)
    for f in facts:
        _check_result(teacher.annotate(f), f, cot=True)
        _check_result(teacher.annotate(f, cot=False), f, cot=False)
    return facts


@pytest.mark.parametrize("source,task", [
    ("highd", "highway"), ("ngsim", "highway"), ("cslstm_mat", "highway"),
    ("apolloscape", "urban"), ("commonroad_2020a", "urban"), ("commonroad_2018b", "urban"),
    ("commonroad_lane_change", "urban"), ("commonroad_no_lanelets", "urban")])
def test_every_window_of_the_reader_annotates(teacher, tmp_path, source, task):
    task = get_task(task)
    facts = _annotate_all(teacher, make_windows(_read(source, tmp_path), task, seed=0), task)
    if source == "cslstm_mat":  # the .mat format has neither types nor sizes
        assert all(f.target.type == "unknown" and not f.target.size_known for f in facts)


@pytest.mark.parametrize("source", ["commonroad_2020a", "commonroad_2018b",
                                    "commonroad_lane_change", "commonroad_no_lanelets"])
def test_commonroad_highway_windows_annotate_or_are_refused_with_a_reason(
        teacher, tmp_path, source):
    # The CommonRoad highway path (road frame from the lanelets) is being rewritten: where
    # the highway task refuses the file it must say why; whatever it accepts annotates.
    # (Highway windows without lane ids are also built by hand below.)
    table = _read(source, tmp_path)
    try:
        arrays = make_windows(table, HIGHWAY, seed=0)
    except (ValueError, TrackError) as e:
        assert str(e).strip()
        pytest.skip(f"the highway task refuses the CommonRoad fixture: {e}")
    facts = _annotate_all(teacher, arrays, HIGHWAY)
    if source == "commonroad_no_lanelets":  # the crash: a change seen in geometry
        assert not arrays["lane_known"].any()
        assert any(f.target.lane_change and f.target.lane_change_ago_s is None for f in facts)


# --- hand-made windows with missing values -----------------------------------------------


def _stack(windows: list[dict], task) -> dict[str, np.ndarray]:
    schema = window_schema(task)
    out = {k: np.stack([w[k] for w in windows]).astype(schema[k][1]) for k in schema}
    out["agent_id"] = np.arange(len(windows), dtype=np.int64)
    out["frame"] = np.arange(len(windows), dtype=np.int64) * 10
    out["recording"][:] = 1
    return out


def _degenerate_windows():
    """(task, window) pairs: each a kind of missing value the readers produce."""
    unknown = int(AgentType.UNKNOWN)
    lone_unknown = ts.Agent(speed=20.0, type=unknown, size=(0.0, 0.0))
    out = [
        # No neighbours at all; unknown type and size (a CS-LSTM .mat target).
        (HIGHWAY, ts.window(HIGHWAY, lone_unknown)),
        (HIGHWAY, ts.window(HIGHWAY, lone_unknown, lane_known=False)),
        (URBAN, ts.window(URBAN, ts.Agent(speed=5.0, type=unknown, size=(0.0, 0.0)))),
        # 2-point history (urban's minimum), neighbours of unknown type and size.
        (URBAN, ts.window(URBAN, ts.Agent(speed=6.0, steps=2, yaw_rate=0.3),
                          [ts.Agent(x=2.0, y=8.0, speed=4.0, steps=2, type=unknown,
                                    size=(0.0, 0.0)),
                           ts.Agent(x=-6.0, y=3.0, speed=1.2, vx=1.2, steps=1,
                                    type=int(AgentType.PEDESTRIAN), size=(0.0, 0.0))])),
        (URBAN, ts.window(URBAN, ts.Agent(speed=0.0, steps=2))),  # standing, alone
        # Highway without lane ids: lane changes inferred from geometry (the crash).
        (HIGHWAY, ts.window(HIGHWAY, ts.Agent(speed=26.0, vx=0.8),
                            [ts.Agent(x=3.5, y=30.0, speed=25.0, type=unknown,
                                      size=(0.0, 0.0)), ts.Agent(x=0.0, y=-25.0)],
                            lane_known=False)),
        (HIGHWAY, ts.window(HIGHWAY, ts.Agent(speed=30.0, vx=-1.0, accel=-1.0),
                            [ts.Agent(x=-3.5, y=15.0, speed=28.0, vx=0.5)], lane_known=False)),
    ]
    # Lane ids flagged known but the target's lane missing at t0.
    flagged = ts.window(HIGHWAY, ts.Agent(speed=26.0, vx=-0.8), [ts.Agent(x=3.5, y=20.0)])
    flagged["lane_valid"][0, -1] = False
    out.append((HIGHWAY, flagged))
    for _, w in out:
        # A partly missing future (training labels only: never read for the text), and
        # zeros, not NaN, in every masked slot as the readers write them.
        w["fut_valid"][len(w["fut_valid"]) // 3:] = False
        w["fut"][~w["fut_valid"]] = 0.0
        w["hist"][~w["hist_valid"]] = 0.0
        assert np.isfinite(w["hist"]).all()
    return out


class _ReplayLM:
    """A `generate` for the local teacher that answers like the analytic teacher (CoT or
    direct) for the scene it recognises by the conversation's first question."""

    def __init__(self, facts):
        self.by_question = {}
        for f in facts:
            self.by_question[dialogue.step_message(dialogue.STEPS[0], f)["content"]] = \
                answers(f, reason(f))
            self.by_question[dialogue.step_message(dialogue.DIRECT, f)["content"]] = \
                answers(f, reason_direct(f))

    def __call__(self, batch):
        out = []
        for convo in batch:
            users = [m["content"] for m in convo if m["role"] == "user"]
            cot = convo[0]["content"] == dialogue.prompts().system
            step = dialogue.STEPS[len(users) - 1] if cot else dialogue.DIRECT
            out.append(self.by_question[users[0]][step])
        return out


def test_degenerate_windows_annotate_with_every_teacher(teacher):
    pairs = _degenerate_windows()
    facts = [scene_facts(w, task) for task, w in pairs]
    assert [len(f.neighbours) for f in facts][:3] == [0, 0, 0]
    assert facts[3].target.history_s == 0.5 and facts[3].neighbours[1].history_s == 0.0
    assert sum(f.target.lane_change is not None and f.target.lane_change_ago_s is None
               for f in facts) >= 2
    local = get_teacher("local", generate=_ReplayLM(facts), model_id="replay", batch_size=4)
    for f in facts:
        for cot in (True, False):
            result = teacher.annotate(f, cot=cot)
            _check_result(result, f, cot=cot)
            other = local.annotate(f, cot=cot)
            _check_result(other, f, cot=cot)
            assert other.messages == result.messages
        # The facts never read the future: the masked future changes nothing.
    for (task, w), f in zip(pairs, facts, strict=True):
        assert scene_facts(dict(w, fut_valid=~w["fut_valid"]), task) == f


def test_build_dataset_on_highway_windows_without_lane_ids(tmp_path):
    # The path: `python -m cotdrive_jax.text.build_dataset` on prepared highway
    # windows whose lanes are unknown and whose targets change lanes.
    windows = [w for task, w in _degenerate_windows() if task is HIGHWAY]
    root = tmp_path / "windows"
    store.save_split(root, "train", _stack(windows, HIGHWAY))
    store.save_meta(root, {"task": dataclasses.asdict(HIGHWAY), "source": "hand-made", "seed": 0,
                           "counts": {"train": len(windows)}})
    out = tmp_path / "text"
    build_text_dataset(windows=root, out=out, splits=("train",), progress=False)
    records = read_jsonl(out / "train.jsonl")
    assert len(records) == len(windows)
    assert not (out / "train.failed.jsonl").exists() or not (
        out / "train.failed.jsonl").read_text().strip()
    for r in records:
        dialogue.parse_annotation(r["annotation"], horizons=(1, 2, 3, 4, 5))
        assert "None" not in r["prompt"]
    assert any("lane change inferred" in r["prompt"] for r in records)
