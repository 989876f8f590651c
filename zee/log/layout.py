"""The layout of a zee log: what the recorder writes and every reader relies on.

* One MCAP **channel per key expression**; the topic is the Zenoh key (``zee/h1/state``). The
  message type is chosen from the key (DESIGN §7): ``<hand>/state`` HandState, ``setpoint``
  JointSetpoint, ``goal/<id>/request`` GraspGoal, ``goal/<id>/feedback`` GoalFeedback,
  ``goal/<id>/result`` GoalResult, ``model`` HandInfo, ``catalog`` ActionCatalog. Every typed
  channel carries its schema. Channel metadata: ``zee.key`` (the key), ``zee.type`` (type name,
  empty when the key has no known type), ``zee.seq=true`` when the MCAP ``sequence`` is the
  message's own ``seq`` (mod 2**32).
* **Timestamps**: ``log_time`` is the wall-clock receive time (taken in the Zenoh callback);
  ``publish_time`` is the message's ``stamp_ns`` where it has one, else the Zenoh sample
  timestamp, else the receive time. ``log_time - publish_time`` is the publisher→recorder latency.
* **Garbage**: a payload that does not decode as its key's type is kept as raw bytes on the topic
  ``<key>/@garbage`` (``message_encoding`` ``application/octet-stream``, metadata
  ``zee.garbage=true``, ``zee.expected=<type>``); recording goes on. ``@`` chunks are verbatim in
  Zenoh, so no real key can ever collide with such a topic. Keys without a known type whose
  payload still decodes (JSON or msgpack) are kept schemaless, in the log's format.
* **Liveliness** of ``zee/**/alive/**`` (appear/vanish, including the tokens alive when recording
  starts) goes to the single channel ``zee/@liveliness`` (LivelinessChange messages).
* Latched keys (model, catalog) are recorded even when they were published before the recorder
  started (history of the cached publishers), once per publication, and repeated at the start of
  every rotated file so each file is self-contained.

Storage: the payloads as they travel on the bus (``message_encoding`` ``msgpack``), each typed channel with
its type's JSON Schema attached (``$ref`` inlined, :mod:`zee.log.schema`); ``zee log export`` writes the
JSON copy Foxglove opens. Why, and what was measured: ``docs/recorder.md``.
"""

from __future__ import annotations

from typing import Literal

from zee.keys import KeySpace

MCAP_MAGIC = b"\x89MCAP0\r\n"
PROFILE = "zee"
FORMAT_VERSION = "1"  # of the ``zee`` metadata record at the start of every file
GARBAGE_SUFFIX = "/@garbage"
RAW_ENCODING = "application/octet-stream"
LIVELINESS_TOPIC = KeySpace().liveliness_topic

StoreFormat = Literal["json", "msgpack"]
