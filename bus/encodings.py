"""The Zenoh encoding every put of this project declares: ``application/msgpack;<schema>``.

Only this module names the schemas. A generic Zenoh tool (``z_sub.py -k 'formation/**'``) then
sees what a payload is instead of guessing (msgpack is not UTF-8 text), and ``formation echo``
picks the decoder by the schema:

    formation.PoseSample   bus/messages.py, the pose key
    formation.Control      bus/messages.py, the control key
    formation.CarReport    formation/process/telemetry.py, the status key
    formation.TableChunk   formation/process/telemetry.py, the telemetry key
    formation.Receipt      formation/process/telemetry.py, the receipt key (recorder -> car)
    formation.Horizon      formation/process/virtual_clock.py, the virtual clock's horizon key

The payload carries its own schema version; the encoding names the message only.
"""

from __future__ import annotations

import zenoh

MSGPACK = "application/msgpack"
SCHEMA_PREFIX = "formation."
POSE = "formation.PoseSample"
CONTROL = "formation.Control"
CAR_REPORT = "formation.CarReport"
TABLE_CHUNK = "formation.TableChunk"
HORIZON = "formation.Horizon"
RECEIPT = "formation.Receipt"
SCHEMAS = (POSE, CONTROL, CAR_REPORT, TABLE_CHUNK, HORIZON, RECEIPT)


def encoding(schema: str) -> zenoh.Encoding:
    """``application/msgpack;<schema>`` (ValueError for a schema not named here)."""
    if schema not in SCHEMAS:
        raise ValueError(f"unknown schema {schema!r}; known: {', '.join(SCHEMAS)}")
    return zenoh.Encoding(f"{MSGPACK};{schema}")


def schema_of(enc: zenoh.Encoding | str) -> str | None:
    """The schema of an ``application/msgpack;formation.*`` encoding, else None."""
    text = str(enc)
    mime, sep, schema = text.partition(";")
    if mime == MSGPACK and sep and schema.startswith(SCHEMA_PREFIX):
        return schema
    return None
