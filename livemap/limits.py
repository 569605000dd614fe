"""Limits and patterns that more than one boundary checks (configuration, the wire, the daemons), each defined
once. Network input is untrusted: these bound what one message may make a daemon hold or do."""

from __future__ import annotations

import re

VEHICLE_ID_PATTERN = r"^[A-Za-z0-9_.:-]{1,64}$"  # a vehicle id; also its ZeroMQ identity on the edge's sockets
VEHICLE_ID = re.compile(VEHICLE_ID_PATTERN)
MAX_VEHICLE_ID_CHARS = 64
MAX_FRAME_ID_CHARS = 256
MAX_REASON_CHARS = 128  # a RESULT's drop reason, a counter key
MAX_TEXT_CHARS = 128  # free text in a control report (a CPU or GPU model name)
MAX_MESSAGE_BYTES = 32 * 1024 * 1024  # one message, all frames; also ZMQ_MAXMSGSIZE on receiving sockets
MAX_DETECTIONS = 1000  # detections in one frame's intermediate
MAX_IMAGE_SIDE_PX = 8192
MAX_OBJECTS_PER_MESSAGE = 100_000  # object states in one delta or snapshot


def is_vehicle_id(value) -> bool:
    return isinstance(value, str) and VEHICLE_ID.match(value) is not None
