#!/usr/bin/env python3
"""Reads a demonstration MCAP file with the official Python `mcap` library.

Prints one JSON object: message counts per topic, schema names and
encodings, the first decoded foxglove.RawImage (width, height, encoding,
step, data length, frame_id) and the decoded /episode records.

Needs: pip install mcap mcap-protobuf-support protobuf
"""

import json
import sys

try:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
except ImportError as error:  # pragma: no cover - depends on the machine
    sys.stderr.write(
        f"check_mcap.py: {error}; install the readers with "
        "`pip install mcap mcap-protobuf-support protobuf`\n"
    )
    sys.exit(2)


def main() -> int:
    if len(sys.argv) != 2:
        sys.stderr.write("usage: check_mcap.py FILE.mcap\n")
        return 2
    counts = {}
    schemas = {}
    first_image = None
    episodes = []
    with open(sys.argv[1], "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = {
                "schema": schema.name if schema else None,
                "schema_encoding": schema.encoding if schema else None,
                "message_encoding": channel.message_encoding,
            }
            if channel.topic == "/episode":
                episodes.append(json.loads(message.data))
    with open(sys.argv[1], "rb") as stream:
        # Decoded through the protobuf descriptor stored in the file.
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, _, _, image in reader.iter_decoded_messages(topics=["/camera/rgb"]):
            first_image = {
                "width": image.width,
                "height": image.height,
                "encoding": image.encoding,
                "step": image.step,
                "data_len": len(image.data),
                "frame_id": image.frame_id,
                "timestamp_ns": image.timestamp.seconds * 10**9 + image.timestamp.nanos,
                "type": type(image).DESCRIPTOR.full_name,
            }
            break
    print(
        json.dumps(
            {
                "counts": counts,
                "schemas": schemas,
                "first_image": first_image,
                "episodes": episodes,
                "metadata": metadata,
                "has_summary": summary is not None,
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
