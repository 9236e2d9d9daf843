"""Route logs written by a real collection: topics and schemas, metadata, the typed reader, the waypoint labels."""

import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from promptdrive.collector.collect import collect
from promptdrive.collector.config import CollectConfig
from promptdrive.collector.geometry import world_to_ego
from google.protobuf.descriptor_pb2 import FileDescriptorSet

from promptdrive.collector.logformat import PROTOBUF_TOPICS, SCHEMA_OF_TOPIC, TOPIC_POSE
from promptdrive.collector.reader import LogError, RouteLog

CONFIG = dict(routes=2, towns=["grid-small-v1"], route_length=120.0, seed=7)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "small"
    collect(CollectConfig(**CONFIG), out, workers=1, quiet=True)
    return out


def test_index_and_summary(run_dir):
    rows = pq.read_table(run_dir / "routes.parquet").to_pylist()
    assert [r["route"] for r in rows] == [0, 1]
    for r in rows:
        assert r["status"] == "ok" and r["failure"] == ""
        assert r["driving_score"] == pytest.approx(r["route_completion"] * r["infraction_penalty"], abs=1e-2)
        assert (run_dir / r["log"]).is_file() and r["frames"] > 10
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["all"]["routes"] == 2
    assert summary["all"]["driving_score"] == pytest.approx(np.mean([r["driving_score"] for r in rows]), abs=1e-3)


def test_topics_schemas_header_and_metadata(run_dir):
    with open(run_dir / "routes" / "route-00000.mcap", "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "promptdrive" and header.library.startswith("promptdrive ")
    channels = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
    for topic, schema in channels.items():
        assert schema.name == SCHEMA_OF_TOPIC[topic]
        if topic in PROTOBUF_TOPICS:  # a FileDescriptorSet that holds the message
            assert schema.encoding == "protobuf"
            fds = FileDescriptorSet.FromString(schema.data)
            assert schema.name.split(".")[-1] in {m.name for f in fds.file for m in f.message_type}
        else:
            assert schema.encoding == "jsonschema" and json.loads(schema.data)["title"] == schema.name
    assert channels[TOPIC_POSE].name == "foxglove.PoseInFrame"
    assert {"/tf", "/ego/gps", "/perception/scene", "/map/route", "/labels/waypoints"} <= set(channels)
    route_meta = meta["promptdrive.route"]
    assert route_meta["town"] == "grid-small-v1" and route_meta["simulator"] == "sumo"
    assert route_meta["config_hash"] == CollectConfig(**CONFIG).digest
    assert json.loads(route_meta["config"])["seed"] == 7


def test_reader_yields_every_frame_at_the_record_rate(run_dir):
    log = RouteLog(run_dir / "routes" / "route-00000.mcap")
    frames = list(log.frames())
    assert len(frames) == log.summary["frames"]
    assert [f.index for f in frames] == list(range(len(frames)))
    assert np.diff([f.time for f in frames]) == pytest.approx(0.5)
    f = frames[5]
    assert f.town == "grid-small-v1" and f.route == 0 and f.weather == log.metadata["weather"]
    assert len(f.plan.next_points) > 0 and f.plan.command_name
    # The first route point ahead lies ahead of the ego, about where the route is.
    assert 0.0 < f.plan.next_points[0][0] < 2.5
    assert log.route.length > 80


def test_future_waypoints_are_the_later_logged_poses_in_the_ego_frame(run_dir):
    frames = list(RouteLog(run_dir / "routes" / "route-00001.mcap").frames())
    for i, f in enumerate(frames):
        later = frames[i + 1 : i + 5]
        # The route may end between two recorded frames: one more waypoint than frames can lie before its end.
        assert len(later) <= f.waypoints_valid <= min(4, len(later) + 1)
        if later:
            expect = world_to_ego([[g.ego.x, g.ego.y] for g in later], f.ego.x, f.ego.y, f.ego.yaw)
            assert np.asarray(f.waypoints[: len(later)]) == pytest.approx(expect, abs=3e-3)
    # Past the end, the waypoints hold the final pose.
    last = frames[-1]
    assert last.waypoints_valid <= 1  # the route ends within a frame period of its last frame
    assert np.ptp(np.asarray(last.waypoints[max(last.waypoints_valid - 1, 0):]), axis=0) == pytest.approx(
        [0, 0], abs=1e-9)


@pytest.fixture(scope="module")
def busy_log(tmp_path_factory):
    """A grid-v1 route in heavy traffic: it follows lead vehicles and passes traffic lights (seed chosen for that)."""
    out = tmp_path_factory.mktemp("busy") / "run"
    collect(CollectConfig(routes=1, towns=["grid-v1"], route_length=150.0, seed=3, density="high", sensors="none"),
            out, workers=1, quiet=True)
    return out / "routes" / "route-00000.mcap"


def test_frames_tell_the_truth_about_the_ego_and_objects(run_dir, busy_log):
    leads = lights = 0
    for path in (run_dir / "routes" / "route-00000.mcap", run_dir / "routes" / "route-00001.mcap", busy_log):
        for f in RouteLog(path).frames():
            assert f.ego.latitude == pytest.approx(math.degrees(f.ego.y / 6378137.0), abs=1e-8)  # y is rounded to mm
            assert 0 <= f.ego.throttle <= 0.75 and 0 <= f.ego.brake <= 1 and -1 <= f.ego.steer <= 1
            for o in f.objects:
                assert o.distance == pytest.approx(math.hypot(o.x, o.y), abs=0.01) and o.distance <= 50.0
            lead = f.affordances.lead_vehicle
            if lead is not None:  # the nearest vehicle ahead in the ego's lane, its gap along the route
                leads += 1
                ahead = next(o for o in f.objects if o.id == lead["id"])
                assert ahead.lane_relation == "same_lane" and ahead.along_route > 0
                assert lead["gap"] == pytest.approx(ahead.along_route - 2.3 - ahead.length / 2, abs=0.02)
                others = [o.along_route for o in f.objects if o.lane_relation == "same_lane" and o.cls != "pedestrian"
                          and o.along_route is not None and o.along_route > 0]
                assert ahead.along_route == min(others)
            light = f.affordances.traffic_light
            if light is not None:
                lights += 1
                assert light["state"] in ("red", "yellow", "green") and light["distance"] >= 0
    assert leads > 0 and lights > 0  # the checks above ran


def test_a_cut_log_is_reported_with_its_path(run_dir, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = (run_dir / "routes" / "route-00000.mcap").read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(LogError, match="cut.mcap"):
        list(RouteLog(cut).frames())
    other = tmp_path / "other.mcap"
    other.write_bytes(b"not an mcap file at all")
    with pytest.raises(LogError, match="other.mcap"):
        RouteLog(other)


# --- one definition per record: schemas, messages and the reader agree ----------------------------------------------

def schema_problems(value, schema: dict, where: str = "$") -> list[str]:
    """What in `value` breaks `schema`, for the part of JSON Schema the log uses (type, properties, required,
    items, minItems / maxItems, anyOf for nullable). Stricter than JSON Schema: an object may hold only the
    properties its schema declares, so a message field that no record declares is found too."""
    if "anyOf" in schema:
        if all(schema_problems(value, s, where) for s in schema["anyOf"]):
            return [f"{where}: {value!r} matches none of {schema['anyOf']}"]
        return []
    kind = schema.get("type")
    types = {"number": (int, float), "integer": (int,), "string": (str,), "boolean": (bool,), "null": (type(None),),
             "array": (list,), "object": (dict,)}
    if kind is not None and (not isinstance(value, types[kind])
                             or (isinstance(value, bool) and kind in ("number", "integer"))):
        return [f"{where}: {type(value).__name__} {value!r}, the schema says {kind}"]
    problems = []
    if kind == "object":
        props = schema.get("properties", {})
        problems += [f"{where}: no {k}" for k in schema.get("required", []) if k not in value]
        if props:
            problems += [f"{where}.{k}: not in the schema" for k in value if k not in props]
        for k, sub in props.items():
            if k in value:
                problems += schema_problems(value[k], sub, f"{where}.{k}")
    if kind == "array":
        if not schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", len(value)):
            problems.append(f"{where}: {len(value)} items")
        for i, item in enumerate(value):
            problems += schema_problems(item, schema.get("items", {}), f"{where}[{i}]")
    return problems


def json_messages(path):
    """(topic, registered JSON schema, message) of every JSON message of a log."""
    with open(path, "rb") as f:
        for schema, channel, m in make_reader(f).iter_messages():
            if channel.message_encoding == "json":
                yield channel.topic, json.loads(schema.data), json.loads(m.data)


@pytest.fixture(scope="module")
def agent_log(tmp_path_factory, sumo_backend):
    """An evaluation's log: a route driven by an agent that answers with waypoints, text and an uncertainty."""
    from promptdrive.collector.agent import AgentOutput
    from promptdrive.collector.config import plan_routes
    from promptdrive.collector.runner import run_route
    from promptdrive.collector.world import Control

    class Talker:
        def setup(self, plan):
            self.calls = 0

        def act(self, obs):
            self.calls += 1
            return AgentOutput(Control(0.0, 0.5 if obs.speed < 5.0 else 0.0, 0.0), waypoints=[(1.0, 0.0), (2.0, 0.1)],
                               text=f"answer {self.calls}", uncertainty=0.2 if self.calls % 2 else None,
                               requeries=self.calls % 3)

    config = CollectConfig(routes=1, towns=["grid-small-v1"], route_length=80.0, seed=5, sensors="none")
    path = tmp_path_factory.mktemp("agent") / "agent.mcap"
    run_route(sumo_backend, plan_routes(config)[0], config, "agent", path, agent=Talker())
    return path


def test_every_message_of_a_log_matches_the_schema_registered_for_its_channel(run_dir, busy_log, agent_log):
    seen = set()
    for path in (*sorted((run_dir / "routes").glob("*.mcap")), busy_log, agent_log):
        for topic, schema, msg in json_messages(path):
            assert schema["title"] == SCHEMA_OF_TOPIC[topic]
            problems = schema_problems(msg, schema)
            assert not problems, (path.name, topic, problems[:5])
            seen.add(topic)
    # Every JSON topic was checked, the evaluation's and the infractions' included.
    assert seen == set(SCHEMA_OF_TOPIC) - PROTOBUF_TOPICS


def test_the_validator_finds_a_field_a_record_adds_and_one_a_message_adds(run_dir):
    from dataclasses import make_dataclass

    from promptdrive.collector.logformat import RECORDS, SCHEMAS, EgoFrame, JsonRecord

    _, schema, ego = next(m for m in json_messages(run_dir / "routes" / "route-00000.mcap") if m[0] == "/ego/state")
    assert schema_problems(ego, SCHEMAS["promptdrive.EgoState"]) == []
    # A field added to the record but not written by the runner: its messages lack it.
    newer = make_dataclass("EgoFrame", [("odometer_m", float)], bases=(EgoFrame,))
    schema = JsonRecord(newer, RECORDS["promptdrive.EgoState"].head).schema()
    assert schema_problems(ego, schema) == ["$: no odometer_m"]
    # A field the runner writes that the record does not declare; and a wrong type.
    assert schema_problems({**ego, "odometer_m": 1.0}, SCHEMAS["promptdrive.EgoState"]) == \
        ["$.odometer_m: not in the schema"]
    assert schema_problems({**ego, "frame": 1.5}, SCHEMAS["promptdrive.EgoState"]) != []


def test_the_schemas_derived_from_the_records_are_the_ones_version_2_registers():
    """A changed hash is a format change: append fields only, or bump LOG_FORMAT_VERSION (docs/log-format.md)."""
    import hashlib

    from promptdrive.collector.logformat import LOG_FORMAT_VERSION, SCHEMAS, schema_bytes

    assert LOG_FORMAT_VERSION == 2
    assert {n: hashlib.sha256(schema_bytes(n)).hexdigest()[:16] for n in SCHEMAS} == {
        "foxglove.FrameTransform": "730bb4b2ac30cab2",
        "foxglove.LocationFix": "6225a05e19c4043f",
        "foxglove.PoseInFrame": "7a3a29566982e46e",
        "foxglove.SceneUpdate": "5db77fa0c86f2ae1",  # + the primitive lists and line colors (appended)
        "promptdrive.Affordances": "42e60a8556494a60",
        "promptdrive.AgentOutput": "49ebb7b1663cce9e",  # + own_control, proposal, guard_*, head_* (appended)
        "promptdrive.EgoState": "d520387e96c116c0",
        "promptdrive.ExpertDecision": "b3cda001be55eae2",
        "promptdrive.Infraction": "e8f1aafb0c7e597b",
        "promptdrive.Objects": "0edd3e9da35f6a5c",
        "promptdrive.RoutePlan": "10d0befb4ec9a3a4",
        "promptdrive.RouteSummary": "1a6436be8920c832",
        "promptdrive.Waypoints": "d57c0da049730470",
    }


def test_a_log_whose_messages_have_fields_appended_reads_as_its_own_version(busy_log, tmp_path):
    """docs/log-format.md: a newer writer only appends fields, and this reader ignores them."""
    from promptdrive.collector.writer import RouteLogWriter

    def appended(msg):
        if isinstance(msg, dict):
            return {**{k: appended(v) for k, v in msg.items()}, "appended_later": [1, "x"]}
        return [appended(v) for v in msg] if isinstance(msg, list) else msg

    newer = tmp_path / "newer.mcap"
    with open(busy_log, "rb") as f, RouteLogWriter(newer) as out:
        reader = make_reader(f)
        for m in reader.iter_metadata():
            out.metadata(m.name, dict(m.metadata))
        for _, channel, m in reader.iter_messages():
            assert channel.message_encoding == "json"  # collected without sensors
            out.write(channel.topic, m.log_time / 1e9, appended(json.loads(m.data)))
    frames = list(RouteLog(newer).frames())
    assert frames == list(RouteLog(busy_log).frames())
    assert any(f.objects for f in frames) and any(f.affordances.lead_vehicle for f in frames)


def test_a_message_is_built_from_its_topics_own_record():
    from promptdrive.collector.logformat import TOPIC_ROUTE, TOPIC_WAYPOINTS, WaypointsFrame, to_message

    labels = WaypointsFrame(dt=0.5, points=[[1.0, 0.0]], valid=1)
    assert to_message(TOPIC_WAYPOINTS, labels, frame=3) == {"frame": 3, "dt": 0.5, "points": [[1.0, 0.0]],
                                                            "valid": 1}
    with pytest.raises(TypeError, match="/route/plan holds frame and a RouteFrame"):
        to_message(TOPIC_ROUTE, labels, frame=3)
    with pytest.raises(TypeError, match="not no head"):
        to_message(TOPIC_WAYPOINTS, labels)


def test_a_version_2_log_written_before_a_field_was_appended_reads_with_its_default(busy_log):
    """The shipped sample log predates /expert/decision's `control`; the reader gives [] for it, as documented."""
    from promptdrive.collector.logformat import TOPIC_EXPERT, from_message

    _, _, decision = next(m for m in json_messages(busy_log) if m[0] == TOPIC_EXPERT)
    assert len(from_message(TOPIC_EXPERT, decision).control) == 3
    older = {k: v for k, v in decision.items() if k != "control"}
    assert from_message(TOPIC_EXPERT, older).control == []
    with pytest.raises(KeyError, match="cause"):  # a field of the version's first logs is not optional
        from_message(TOPIC_EXPERT, {k: v for k, v in decision.items() if k != "cause"})
