"""The wire contract of robograft: key expressions, sample types, one codec.

Samples on the wire are plain msgpack maps with named fields, so any msgpack
client can read the bus without this package. This package imports nothing of
robograft's.
"""
from bus_schema.keys import (  # noqa: F401
    DEFAULT_ENDPOINT,
    LAUNCHER_SOURCE,
    KeyError_,
    active_key,
    active_pattern,
    alive_key,
    alive_pattern,
    ctl_key,
    data_pattern,
    data_topic,
    health_key,
    health_pattern,
    key,
    parse_key,
    parse_key_or_none,
    plane_pattern,
    rebase,
    robot_kind,
    status_key,
    status_pattern,
    topic_pattern,
)
from bus_schema.samples import (  # noqa: F401
    SCHEMA_VERSION,
    SAMPLE_TYPES,
    OBS_FIELDS,
    header,
    Heartbeat,
    decode_heartbeat,
    obs_field_names,
    obs_vector,
    validate,
    DecodeError,
    decode,
    encode,
    sample_type_for_key,
)
from bus_schema.events import SIMULATOR_EVENTS, event_data_problem  # noqa: F401
