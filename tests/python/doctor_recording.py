"""Writes a copy of a Rally recording with one observation changed, for the test that
`rally replay --world` finds it (tests/tests/recording.rs).

    doctor_recording.py IN.mcap OUT.mcap TICK

Every record is copied as read (header profile, schemas, channels, messages in log-time
order, attachments) except the raw observation frame of tick TICK, whose ball z gets the
next float up, and that observation's JSON on /rally/ball, which gets the same value so
that the copy stays self-consistent. Prints the old and new value, as JSON.
"""

import json
import math
import struct
import sys

from mcap.reader import make_reader
from mcap.writer import CompressionType
from mcap.writer import Writer

OBSERVATION = struct.Struct("<QQdQQ8d3dII")
BALL_Z = 2 + 3 + 8 + 2  # sequence, episode, sim_time_s, send_ns, deadline_ns, joints[8], ball x, y


def doctor(source, target, tick):
    with open(source, "rb") as inp, open(target, "wb") as out:
        reader = make_reader(inp)
        header = reader.get_header()
        writer = Writer(out, compression=CompressionType.NONE)
        writer.start(profile=header.profile, library=header.library)
        summary = reader.get_summary()
        schema_ids, channel_ids = {}, {}
        for schema_id, schema in summary.schemas.items():
            schema_ids[schema_id] = writer.register_schema(
                name=schema.name, encoding=schema.encoding, data=schema.data
            )
        for channel_id, channel in summary.channels.items():
            channel_ids[channel_id] = writer.register_channel(
                topic=channel.topic,
                message_encoding=channel.message_encoding,
                schema_id=schema_ids.get(channel.schema_id, 0),
                metadata=channel.metadata,
            )
        changed = None
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            data = message.data
            if channel.topic == "/rally/frames/observation":
                fields = list(OBSERVATION.unpack(data))
                if fields[0] == tick:
                    old = fields[BALL_Z]
                    fields[BALL_Z] = math.nextafter(old, math.inf)
                    changed = (old, fields[BALL_Z])
                    data = OBSERVATION.pack(*fields)
            elif channel.topic == "/rally/ball" and changed is not None:
                value = json.loads(data)
                if value["tick"] == tick:
                    value["position"]["z"] = changed[1]
                    data = json.dumps(value).encode()
            writer.add_message(
                channel_id=channel_ids[channel.id],
                log_time=message.log_time,
                data=data,
                publish_time=message.publish_time,
                sequence=message.sequence,
            )
        for attachment in reader.iter_attachments():
            writer.add_attachment(
                create_time=attachment.create_time,
                log_time=attachment.log_time,
                name=attachment.name,
                media_type=attachment.media_type,
                data=attachment.data,
            )
        writer.finish()
    if changed is None:
        sys.exit(f"no observation of tick {tick} in {source}")
    print(json.dumps({"old": changed[0], "new": changed[1]}))


if __name__ == "__main__":
    doctor(sys.argv[1], sys.argv[2], int(sys.argv[3]))
