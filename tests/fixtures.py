"""Writers of tiny files in each real source format (tests write them into tmp_path).

Nothing binary is committed: every fixture is generated here, in the source's own
layout and units, so the readers are tested against the formats as published.
"""

from __future__ import annotations

import importlib.util
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd

from cotdrive_jax.data import sumo_scenarios

FT = 0.3048

# ---------------------------------------------------------------------------- highD

HIGHD_TRACK_COLUMNS = [
    "frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
    "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
    "precedingXVelocity", "precedingId", "followingId", "leftPrecedingId",
    "leftAlongsideId", "leftFollowingId", "rightPrecedingId", "rightAlongsideId",
    "rightFollowingId", "laneId"]
HIGHD_META_COLUMNS = [
    "id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class",
    "drivingDirection", "traveledDistance", "minXVelocity", "maxXVelocity",
    "meanXVelocity", "minDHW", "minTHW", "minTTC", "numLaneChanges"]
HIGHD_RECORDING_COLUMNS = [
    "id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime",
    "duration", "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars",
    "numTrucks", "upperLaneMarkings", "lowerLaneMarkings"]

# Image y (down) of the lane lines: upper carriageway lanes 2, 3; lower lanes 5, 6.
UPPER_MARKINGS = (8.0, 11.75, 15.5)
LOWER_MARKINGS = (21.0, 24.75, 28.5)
LANE_CENTRE_Y = {2: 9.875, 3: 13.625, 5: 22.875, 6: 26.625}


def highd_vehicle(vid: int, direction: int, lanes: list[int], *, n: int = 50,
                  first_frame: int = 1, speed: float = 30.0, x0: float = 200.0,
                  length: float = 4.5, width: float = 1.8, cls: str = "Car",
                  frame_rate: float = 25.0) -> dict:
    """One highD vehicle: `lanes` = (start lane, end lane); a change happens mid-track.

    Returns the centre track in image coordinates plus its sizes; `highd_rows` turns it
    into tracks.csv rows (upper-left corner, as highD stores it).
    """
    t = np.arange(n) / frame_rate
    vx = -speed if direction == 1 else speed
    xc = x0 + vx * t
    y_from, y_to = LANE_CENTRE_Y[lanes[0]], LANE_CENTRE_Y[lanes[-1]]
    s = np.clip((np.arange(n) - n * 0.3) / (n * 0.4), 0.0, 1.0)  # 0 -> 1 in the middle
    yc = y_from + (y_to - y_from) * s
    vy = np.gradient(yc, t) if n > 1 else np.zeros(n)
    mid = 0.5 * (y_from + y_to)
    lane = np.where((yc - mid) * np.sign(y_to - y_from) < 0, lanes[0], lanes[-1]) \
        if y_to != y_from else np.full(n, lanes[0])
    return {"id": vid, "direction": direction, "frame": first_frame + np.arange(n),
            "xc": xc, "yc": yc, "vx": np.full(n, vx), "vy": vy, "lane": lane,
            "length": length, "width": width, "cls": cls}


def highd_rows(v: dict) -> pd.DataFrame:
    n = len(v["frame"])
    df = pd.DataFrame(0.0, index=np.arange(n), columns=HIGHD_TRACK_COLUMNS)
    df["frame"] = v["frame"]
    df["id"] = v["id"]
    df["x"] = np.round(v["xc"] - v["length"] / 2, 4)
    df["y"] = np.round(v["yc"] - v["width"] / 2, 4)
    df["width"] = v["length"]
    df["height"] = v["width"]
    df["xVelocity"] = np.round(v["vx"], 4)
    df["yVelocity"] = np.round(v["vy"], 4)
    df["laneId"] = v["lane"]
    for c in ("frame", "id", "precedingId", "followingId", "leftPrecedingId",
              "leftAlongsideId", "leftFollowingId", "rightPrecedingId", "rightAlongsideId",
              "rightFollowingId", "laneId"):
        df[c] = df[c].astype(int)
    return df


def default_highd_vehicles(frame_rate: float = 25.0) -> list[dict]:
    return [
        highd_vehicle(1, 1, [2, 3], frame_rate=frame_rate, x0=380.0),  # upper, moves LEFT
        highd_vehicle(2, 2, [5, 6], frame_rate=frame_rate, x0=20.0),  # lower, moves RIGHT
        highd_vehicle(3, 2, [6], frame_rate=frame_rate, x0=60.0, speed=22.0,
                      length=12.0, width=2.5, cls="Truck"),
    ]


def write_highd(directory: str | Path, recording: int = 1, *, frame_rate: float = 25.0,
                vehicles: list[dict] | None = None, stated_rate: float | None = None) -> Path:
    """Write NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv; return tracks path.

    `stated_rate` writes a different frameRate into recordingMeta than the data has.
    """
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    vehicles = default_highd_vehicles(frame_rate) if vehicles is None else vehicles
    tracks = pd.concat([highd_rows(v) for v in vehicles], ignore_index=True)
    meta = pd.DataFrame({
        "id": [v["id"] for v in vehicles],
        "width": [v["length"] for v in vehicles],
        "height": [v["width"] for v in vehicles],
        "initialFrame": [int(v["frame"][0]) for v in vehicles],
        "finalFrame": [int(v["frame"][-1]) for v in vehicles],
        "numFrames": [len(v["frame"]) for v in vehicles],
        "class": [v["cls"] for v in vehicles],
        "drivingDirection": [v["direction"] for v in vehicles],
    })
    for c in HIGHD_META_COLUMNS:
        if c not in meta:
            meta[c] = 0
    meta = meta[HIGHD_META_COLUMNS]
    rec = pd.DataFrame([{
        "id": recording, "frameRate": stated_rate or frame_rate, "locationId": 2,
        "speedLimit": -1, "month": "09.2017", "weekDay": "Tue", "startTime": "08:38",
        "duration": 2.0, "totalDrivenDistance": 100.0, "totalDrivenTime": 10.0,
        "numVehicles": len(vehicles), "numCars": 2, "numTrucks": 1,
        "upperLaneMarkings": ";".join(f"{m:g}" for m in UPPER_MARKINGS),
        "lowerLaneMarkings": ";".join(f"{m:g}" for m in LOWER_MARKINGS)}])[
        HIGHD_RECORDING_COLUMNS]
    pre = d / f"{recording:02d}_"
    tracks.to_csv(f"{pre}tracks.csv", index=False)
    meta.to_csv(f"{pre}tracksMeta.csv", index=False)
    rec.to_csv(f"{pre}recordingMeta.csv", index=False)
    return Path(f"{pre}tracks.csv")


# --------------------------------------------------------------------------- common


def edit_lines(path: str | Path, fn) -> None:
    """Rewrite a text file through fn(list of lines without newlines) -> list."""
    p = Path(path)
    lines = p.read_text().splitlines()
    p.write_text("\n".join(fn(lines)) + "\n")


def replace_field(path: str | Path, line: int, field: int, value: str, sep: str = ",") -> None:
    """Set field `field` (0-based) of 1-based `line` to `value`."""
    def fn(lines):
        parts = lines[line - 1].split(sep) if sep != " " else lines[line - 1].split()
        parts[field] = value
        lines[line - 1] = (sep if sep != " " else " ").join(parts)
        return lines
    edit_lines(path, fn)


def truncate_last_line(path: str | Path, keep_fraction: float = 0.4) -> None:
    """Cut the file's last line mid-row (no trailing newline), as an aborted copy does."""
    p = Path(path)
    text = p.read_text().rstrip("\n")
    head, last = text.rsplit("\n", 1)
    p.write_text(head + "\n" + last[: max(1, int(len(last) * keep_fraction))])


# ---------------------------------------------------------------------------- NGSIM

NGSIM_COLUMNS = ["Vehicle_ID", "Frame_ID", "Total_Frames", "Global_Time", "Local_X",
                 "Local_Y", "Global_X", "Global_Y", "v_Length", "v_Width", "v_Class",
                 "v_Vel", "v_Acc", "Lane_ID", "Preceding", "Following", "Space_Headway",
                 "Time_Headway"]
NGSIM_LANE_WIDTH = 12.0  # feet


def ngsim_vehicle(vid: int, lanes: list[int], *, n: int = 60, first_frame: int = 100,
                  speed: float = 50.0, y0: float = 100.0, length: float = 15.0,
                  width: float = 6.0, v_class: int = 2) -> pd.DataFrame:
    """Rows of one NGSIM vehicle in feet at 10 Hz; a lane change happens mid-track."""
    f = first_frame + np.arange(n)
    t = np.arange(n) / 10.0
    x_from = NGSIM_LANE_WIDTH * (lanes[0] - 0.5)
    x_to = NGSIM_LANE_WIDTH * (lanes[-1] - 0.5)
    s = np.clip((np.arange(n) - n * 0.3) / (n * 0.4), 0.0, 1.0)
    local_x = x_from + (x_to - x_from) * s
    lane = np.floor(local_x / NGSIM_LANE_WIDTH).astype(int) + 1
    df = pd.DataFrame({
        "Vehicle_ID": vid, "Frame_ID": f, "Total_Frames": n,
        "Global_Time": 1118846979700 + f * 100, "Local_X": np.round(local_x, 3),
        "Local_Y": np.round(y0 + speed * t, 3), "Global_X": 6451137.641,
        "Global_Y": 1873344.962, "v_Length": length, "v_Width": width,
        "v_Class": v_class, "v_Vel": speed, "v_Acc": 0.0, "Lane_ID": lane,
        "Preceding": 0, "Following": 0, "Space_Headway": 0.0, "Time_Headway": 0.0})
    return df[NGSIM_COLUMNS]


def default_ngsim_vehicles() -> list[pd.DataFrame]:
    return [ngsim_vehicle(1, [2, 3]),  # moves RIGHT (lane 2 -> 3)
            ngsim_vehicle(2, [1], y0=150.0, speed=40.0),
            ngsim_vehicle(3, [3], y0=60.0, speed=45.0, length=40.0, width=8.5, v_class=3)]


def write_ngsim_txt(path: str | Path, vehicles: list[pd.DataFrame] | None = None) -> Path:
    """The original trajectories-*.txt layout: no header, whitespace, 18 columns."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    df = pd.concat(default_ngsim_vehicles() if vehicles is None else vehicles,
                   ignore_index=True)
    lines = [" ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in row)
             for row in df.itertuples(index=False)]
    p.write_text("".join(f"   {ln}\r\n" for ln in lines))  # real files: CRLF, indented
    return p


def write_ngsim_csv(path: str | Path, vehicles: list[pd.DataFrame] | None = None, *,
                    location: list[str] | None = None) -> Path:
    """The CSV export layout: a header with the NGSIM names plus extra columns."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    vs = default_ngsim_vehicles() if vehicles is None else vehicles
    parts = []
    for i, v in enumerate(vs):
        v = v.copy()
        v["O_Zone"] = ""
        v["Location"] = location[i] if location else "us-101"
        parts.append(v)
    df = pd.concat(parts, ignore_index=True).rename(columns={"v_Length": "v_length"})
    df.to_csv(p, index=False)
    return p


# ------------------------------------------------------------------------ ApolloScape


def apollo_rows(oid: int, otype: int, *, n: int = 8, first_frame: int = 1,
                x0: float = 10.0, y0: float = 5.0, vx: float = 4.0, vy: float = 0.0,
                heading: float = 0.0, rate: float = 2.0, length: float = 4.0,
                width: float = 1.8) -> pd.DataFrame:
    t = np.arange(n) / rate
    return pd.DataFrame({
        "frame_id": first_frame + np.arange(n), "object_id": oid, "object_type": otype,
        "x": np.round(x0 + vx * t, 4), "y": np.round(y0 + vy * t, 4), "z": 0.0,
        "length": length, "width": width, "height": 1.5, "heading": heading})


def default_apollo_rows() -> list[pd.DataFrame]:
    return [apollo_rows(1, 1, vx=4.0),  # car moving +x at 4 m/s
            apollo_rows(2, 3, vx=0.0, vy=1.0, x0=20.0, heading=1.5707963,
                        length=0.5, width=0.5),  # pedestrian walking +y
            apollo_rows(3, 2, vx=0.0, heading=0.7, length=10.0, width=2.5),  # parked truck
            apollo_rows(4, 4, vx=0.0, vy=-3.0, x0=30.0, y0=20.0)]  # cyclist moving -y


def write_apollo(path: str | Path, rows: list[pd.DataFrame] | None = None) -> Path:
    """Whitespace-separated, no header, sorted by frame like the released files."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    df = pd.concat(default_apollo_rows() if rows is None else rows, ignore_index=True)
    df = df.sort_values(["frame_id", "object_id"], kind="stable")
    df.to_csv(p, sep=" ", header=False, index=False)
    return p


# ------------------------------------------------------------------------- CommonRoad


def _cr_obstacles(true_dt: float, n: int, version: str) -> str:
    """Two dynamic obstacles moving along +x (car 10 m/s, truck 8 m/s)."""
    out = []
    for oid, otype, v, y, (length, width) in ((101, "car", 10.0, 1.75, (4.5, 1.8)),
                                               (102, "truck", 8.0, 5.25, (10.0, 2.5))):
        def state(k, tag, v=v, y=y):
            return (f"<{tag}><position><point><x>{5.0 + v * k * true_dt:.4f}</x>"
                    f"<y>{y}</y></point></position><orientation><exact>0.0</exact>"
                    f"</orientation><time><exact>{k}</exact></time><velocity><exact>{v}"
                    f"</exact></velocity><acceleration><exact>0.0</exact></acceleration>"
                    f"</{tag}>")
        head = (f'<dynamicObstacle id="{oid}">' if version == "2020a" else
                f'<obstacle id="{oid}">\n    <role>dynamic</role>')
        tail = "</dynamicObstacle>" if version == "2020a" else "</obstacle>"
        traj = "\n".join("      " + state(k, "state") for k in range(1, n))
        out.append(f"""  {head}
    <type>{otype}</type>
    <shape><rectangle><length>{length}</length><width>{width}</width></rectangle></shape>
    {state(0, "initialState")}
    <trajectory>
{traj}
    </trajectory>
  {tail}""")
    return "\n".join(out)


LANELET = """  <lanelet id="1">
    <leftBound><point><x>0.0</x><y>7.0</y></point><point><x>200.0</x><y>7.0</y></point>
      <lineMarking>solid</lineMarking></leftBound>
    <rightBound><point><x>0.0</x><y>0.0</y></point><point><x>200.0</x><y>0.0</y></point>
      <lineMarking>solid</lineMarking></rightBound>
    {extra}
  </lanelet>"""


def write_commonroad_2020a(path: str | Path, *, dt: float = 0.1,
                           true_dt: float | None = None, n: int = 6) -> Path:
    """A minimal 2020a scenario: one straight lanelet, two dynamic obstacles.

    `dt` is written as timeStepSize; positions advance with `true_dt` (default dt), so
    a different true_dt makes a file with a wrong time step.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(f"""<?xml version='1.0' encoding='UTF-8'?>
<commonRoad timeStepSize="{dt}" commonRoadVersion="2020a" author="cotdrive tests"
    affiliation="none" source="hand written" benchmarkID="DEU_Test-1_1_T-1"
    date="2020-01-01">
  <location><geoNameId>-999</geoNameId><gpsLatitude>999</gpsLatitude>
    <gpsLongitude>999</gpsLongitude></location>
  <scenarioTags><Highway/></scenarioTags>
{LANELET.format(extra="<laneletType>highway</laneletType>")}
{_cr_obstacles(true_dt or dt, n, "2020a")}
</commonRoad>
""")
    return p


def write_commonroad_2018b(path: str | Path, *, dt: float = 0.1,
                           true_dt: float | None = None, n: int = 6) -> Path:
    """A minimal 2018b scenario: `<obstacle>` elements with `<role>dynamic</role>`."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(f"""<?xml version='1.0' encoding='UTF-8'?>
<commonRoad commonRoadVersion="2018b" benchmarkID="USA_US101-1_1_T-1" date="2018-01-01"
    author="cotdrive tests" affiliation="none" source="hand written" tags="highway"
    timeStepSize="{dt}">
{LANELET.format(extra="<speedLimit>30.0</speedLimit>")}
{_cr_obstacles(true_dt or dt, n, "2018b")}
</commonRoad>
""")
    return p


def have_sumo() -> bool:
    """SUMO's binaries and libsumo are importable (tests that simulate skip otherwise)."""
    try:
        sumo_scenarios.find_binary("sumo")
        sumo_scenarios.find_binary("netconvert")
        sumo_scenarios.import_libsumo()
    except sumo_scenarios.SumoNotFoundError:
        return False
    return True


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> None:
    """Terminate a server the test started; kill it if it does not exit in `timeout` s."""
    proc.terminate()
    try:
        proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def load_script(path: str | Path, name: str):
    """A script that is not in a package (launch/*.py, notebooks/run_all.py) as a module."""
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
