"""Reads a Rally recording back with the official Python `mcap` reader and checks it
(tests/tests/recording.rs runs it): every channel of docs/RECORDING.md is there with its
encoding, every JSON message is valid against its channel's JSON schema, the raw frames
decode to the values of the JSON channels, and every tick of the run is there once.

    python tests/python/check_recording.py RUN.mcap        # prints a JSON summary
    python tests/python/check_recording.py --write-foreign OUT.mcap

Exits 1 with the first failed check.
"""

import copy
import json
import os
import struct
import sys

import jsonschema
from mcap.reader import make_reader
from mcap.writer import Writer

OBSERVATION = struct.Struct("<QQdQQ8d3dII")  # 136 bytes
COMMAND = struct.Struct("<QQQQ8dQII")  # 112 bytes
JSON_TOPICS = {
    "/rally/joint_states": "rally.JointStates",
    "/rally/ball": "rally.BallState",
    "/rally/command": "rally.Command",
    "/rally/miss": "rally.Miss",
    "/rally/param_swap": "rally.ParamSwap",
    "/rally/config": "rally.RunConfig",
    "/rally/report": "rally.RunReport",
    "/scene": "foxglove.SceneUpdate",
}
FRAME_TOPICS = {"/rally/frames/observation": OBSERVATION, "/rally/frames/command": COMMAND}


# Foxglove's own published schema of the message its 3-D panel draws (foxglove/README.md).
FOXGLOVE_SCENE_UPDATE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "foxglove", "SceneUpdate.json")


def closed(schema):
    """`schema` with every object that names its properties closed to them: a field Foxglove
    does not name is then an error, not ignored (its published schemas leave objects open)."""
    schema = copy.deepcopy(schema)

    def close(node):
        if isinstance(node, dict):
            if node.get("type") == "object" and "properties" in node:
                node.setdefault("additionalProperties", False)
            for value in node.values():
                close(value)
        elif isinstance(node, list):
            for value in node:
                close(value)

    close(schema)
    return schema


def foxglove_scene_validator():
    with open(FOXGLOVE_SCENE_UPDATE) as stream:
        schema = json.load(stream)
    if schema.get("title") != "foxglove.SceneUpdate":
        fail(f"{FOXGLOVE_SCENE_UPDATE} is not foxglove.SceneUpdate's schema")
    schema = closed(schema)
    jsonschema.Draft7Validator.check_schema(schema)
    return jsonschema.Draft7Validator(schema)


def scene_mutants(message):
    """Copies of a valid /scene message that Foxglove would not read: a misspelt field, a
    number given as a string, a colour given as a list."""
    misspelt = copy.deepcopy(message)
    misspelt["entities"][0]["cube"] = misspelt["entities"][0].pop("cubes")
    as_string = copy.deepcopy(message)
    as_string["entities"][2]["spheres"][0]["size"]["x"] = "0.04"
    as_list = copy.deepcopy(message)
    colour = as_list["entities"][0]["cubes"][0]["color"]
    as_list["entities"][0]["cubes"][0]["color"] = [colour["r"], colour["g"], colour["b"], colour["a"]]
    return {"misspelt field": misspelt, "number as string": as_string, "colour as list": as_list}


def fail(message):
    print(f"check_recording: {message}", file=sys.stderr)
    sys.exit(1)


def check(path):
    with open(path, "rb") as stream:
        reader = make_reader(stream)
        header = reader.get_header()
        if header.profile != "rally":
            fail(f"profile {header.profile!r}")
        summary = reader.get_summary()
        topics = {channel.topic: channel for channel in summary.channels.values()}
        for topic, name in JSON_TOPICS.items():
            channel = topics.get(topic) or fail(f"no channel {topic}")
            schema = summary.schemas[channel.schema_id]
            if channel.message_encoding != "json" or schema.encoding != "jsonschema" or schema.name != name:
                fail(f"{topic}: {channel.message_encoding} / {schema.encoding} / {schema.name}")
        for topic, layout in FRAME_TOPICS.items():
            channel = topics.get(topic) or fail(f"no channel {topic}")
            if channel.message_encoding != "rally.frame.v3" or int(channel.metadata["bytes"]) != layout.size:
                fail(f"{topic}: {channel.message_encoding} {channel.metadata}")
        validators = {}
        for channel in summary.channels.values():
            if channel.schema_id:
                schema = json.loads(summary.schemas[channel.schema_id].data)
                jsonschema.Draft202012Validator.check_schema(schema)
                validators[channel.id] = jsonschema.Draft202012Validator(schema)

        foxglove = foxglove_scene_validator()
        foxglove_checked, first_scene = 0, None
        counts = {}
        observations, joint_states, balls, scene_ticks = {}, {}, {}, []
        command_frames, commands, misses, swaps = [], [], [], []
        config = report = None
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic in FRAME_TOPICS:
                layout = FRAME_TOPICS[channel.topic]
                if len(message.data) != layout.size:
                    fail(f"{channel.topic}: a message of {len(message.data)} bytes")
                values = layout.unpack(message.data)
                if channel.topic == "/rally/frames/observation":
                    tick = values[0]
                    if tick in observations:
                        fail(f"tick {tick} recorded twice")
                    observations[tick] = values
                    if message.log_time != values[3]:
                        fail(f"tick {tick}: log time {message.log_time} is not its send stamp {values[3]}")
                else:
                    command_frames.append(values)
                continue
            data = json.loads(message.data)
            errors = sorted(validators[channel.id].iter_errors(data), key=str)
            if errors:
                fail(f"{channel.topic}: {errors[0].message} in {message.data[:200]!r}")
            if channel.topic == "/rally/joint_states":
                joint_states[data["tick"]] = data
            elif channel.topic == "/rally/ball":
                balls[data["tick"]] = data
            elif channel.topic == "/scene":
                ids = [entity["id"] for entity in data["entities"]]
                if ids != ["table", "net", "ball", "arm"] or len(data["entities"][3]["cylinders"]) != 6:
                    fail(f"scene entities {ids}")
                scene_ticks.append(message.log_time)
                errors = sorted(foxglove.iter_errors(data), key=str)
                if errors:
                    fail(f"/scene against Foxglove's SceneUpdate schema: {errors[0].message} at {list(errors[0].absolute_path)}")
                foxglove_checked += 1
                first_scene = first_scene or data
            elif channel.topic == "/rally/command":
                commands.append(data)
            elif channel.topic == "/rally/miss":
                misses.append(data)
            elif channel.topic == "/rally/param_swap":
                swaps.append(data)
            elif channel.topic == "/rally/config":
                config = data
            elif channel.topic == "/rally/report":
                report = data
        if config is None or report is None:
            fail("no config or no report")
        run = report["report"]
        cycles = run["cycles"]
        if report["dropped"] == 0:
            if sorted(observations) != list(range(cycles)):
                fail(f"{len(observations)} observation frames for {cycles} cycles")
            if len(scene_ticks) != cycles:
                fail(f"{len(scene_ticks)} scene updates for {cycles} cycles")
            if len(misses) != run["deadline_misses"]:
                fail(f"{len(misses)} misses recorded, {run['deadline_misses']} in the report")
            causes = {}
            for miss in misses:
                causes[miss["cause"]] = causes.get(miss["cause"], 0) + 1
            for cause, count in run["miss_causes"].items():
                if causes.get(cause, 0) != count:
                    fail(f"{causes} misses by cause, the report says {run['miss_causes']}")
            on_time = sum(1 for c in commands if c["on_time"])
            if on_time + run["deadline_misses"] != cycles:
                fail(f"{on_time} commands on time and {run['deadline_misses']} misses in {cycles} cycles")
        if set(joint_states) != set(observations) or set(balls) != set(observations):
            fail("the JSON channels and the frames hold different ticks")
        for tick, values in observations.items():
            joints, ball = list(values[5:13]), list(values[13:16])
            if joint_states[tick]["position"] != joints:
                fail(f"tick {tick}: joint states {joint_states[tick]['position']} against the frame's {joints}")
            position = balls[tick]["position"]
            if [position["x"], position["y"], position["z"]] != ball:
                fail(f"tick {tick}: ball {position} against the frame's {ball}")
        if len(command_frames) != len(commands):
            fail(f"{len(command_frames)} command frames, {len(commands)} commands")
        for frame, command in zip(command_frames, commands):
            if frame[0] != command["tick"] or list(frame[4:12]) != command["velocity"]:
                fail(f"command frame {frame[:1]} against {command['tick']}")
        # The check can fail: each mutant of a real message is refused.
        mutants_refused = []
        if first_scene is not None:
            for name, mutant in scene_mutants(first_scene).items():
                if foxglove.is_valid(mutant):
                    fail(f"Foxglove's schema accepted a /scene message with a {name}")
                mutants_refused.append(name)
        attachments = [(a.name, a.media_type) for a in reader.iter_attachments()]
        print(json.dumps({
            "cycles": cycles,
            "observations": len(observations),
            "commands": len(commands),
            "policy_commands": len({c["tick"] for c in commands if not c["standby"]}),
            "misses": len(misses),
            "injected_miss_ticks": sorted(m["tick"] for m in misses if m["injected"]),
            "swaps": len(swaps),
            "dropped": report["dropped"],
            "counts": counts,
            "attachments": attachments,
            "mode": config["mode"],
            "foxglove_scene_messages": foxglove_checked,
            "foxglove_mutants_refused": mutants_refused,
        }))


def write_foreign(path):
    """A well-formed MCAP file of another profile: what `rally replay` must refuse."""
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="ros2", library="check_recording")
        schema = writer.register_schema(name="std_msgs/String", encoding="jsonschema", data=b'{"type": "object"}')
        channel = writer.register_channel(topic="/chatter", message_encoding="json", schema_id=schema)
        writer.add_message(channel, log_time=1, publish_time=1, data=b'{"data": "hello"}')
        writer.finish()


if __name__ == "__main__":
    if sys.argv[1] == "--write-foreign":
        write_foreign(sys.argv[2])
    else:
        check(sys.argv[1])
