"""The Zenoh runtime shared by every zee service. Callers write ``from zee import bus`` and ``bus.X``;
this package's interface is the names below, from its modules, one concept each:

* :mod:`.session`: session configs (:func:`peer_config`, :func:`client_config`, :func:`router_config`,
  :func:`embedded_config`, :func:`session_config` with file / environment overrides, which that module
  lists) and :func:`open_session`, a context manager that always closes the session.
* Key space (DESIGN §7): :class:`KeySpace` and :class:`HandKeys`, defined in :mod:`zee.keys`
  (``ZEE_PREFIX`` prepends a deployment prefix, see :meth:`KeySpace.from_env`).
* :mod:`.codec`: msgpack / JSON payloads (:func:`encode_payload`, :func:`decode_payload`).
* :mod:`.rpc`: queryables (:func:`rpc_handler`, :func:`declare_rpc`) that decode requests, turn failures
  into :class:`~schemas.messages.ErrorReply` error replies (:func:`error_reply`) and never raise into
  Zenoh; :func:`call` is the matching client and raises :class:`RpcError`.
* :mod:`.streams`: :class:`MsgPublisher` and :class:`TypedSubscriber` (garbage is counted, never raised);
  :mod:`.latched`: publishers whose last sample late subscribers get; :mod:`.throttle`: :class:`LogThrottle`.
* :mod:`.presence`: :func:`declare_alive` and :class:`PresenceWatcher`.
* :mod:`.shutdown`: :func:`stop_on_signals` and :func:`run_until_signal`.
"""

from schemas.messages import MSGPACK_ENCODER, ErrorCode, ErrorReply, msgpack_decoder
from zee.errors import RpcError
from zee.keys import (
    DEFAULT_ROOT,
    ENV_PREFIX,
    RPC_NAMES,
    HandKeys,
    InvalidHandId,
    InvalidKeyChunk,
    KeySpace,
    validate_chunk,
    validate_hand_id,
)

from .codec import JSON, MSGPACK, WireFormat, decode_payload, encode_payload, wire_format
from .latched import declare_latched_messages, declare_latched_publisher, declare_latched_subscriber
from .presence import PresenceWatcher, declare_alive
from .rpc import MAX_ERROR_MESSAGE, call, declare_rpc, decoded_replies, error_reply, rpc_handler
from .session import (
    DEFAULT_LEASE_MS,
    DEFAULT_PORT,
    ENV_AUTH,
    ENV_CONFIG,
    ENV_CONNECT,
    ENV_LISTEN,
    ENV_MODE,
    JOIN_WAIT_S,
    LOCALHOST,
    BadSessionConfig,
    Mode,
    PortInUse,
    client_config,
    embedded_config,
    free_port,
    linked,
    loopback,
    open_session,
    peer_config,
    router_config,
    session_config,
    uses_session_env,
)
from .shutdown import StopEvent, run_until_signal, stop_on_signals
from .streams import KeyCache, MsgPublisher, TypedSubscriber
from .throttle import LogThrottle

__all__ = [
    "DEFAULT_LEASE_MS",
    "DEFAULT_PORT",
    "DEFAULT_ROOT",
    "ENV_AUTH",
    "ENV_CONFIG",
    "ENV_CONNECT",
    "ENV_LISTEN",
    "ENV_MODE",
    "ENV_PREFIX",
    "JOIN_WAIT_S",
    "JSON",
    "LOCALHOST",
    "MAX_ERROR_MESSAGE",
    "MSGPACK",
    "MSGPACK_ENCODER",
    "RPC_NAMES",
    "BadSessionConfig",
    "ErrorCode",
    "ErrorReply",
    "HandKeys",
    "InvalidHandId",
    "InvalidKeyChunk",
    "KeyCache",
    "KeySpace",
    "LogThrottle",
    "Mode",
    "MsgPublisher",
    "PortInUse",
    "PresenceWatcher",
    "RpcError",
    "StopEvent",
    "TypedSubscriber",
    "WireFormat",
    "call",
    "client_config",
    "declare_alive",
    "declare_latched_messages",
    "declare_latched_publisher",
    "declare_latched_subscriber",
    "declare_rpc",
    "decode_payload",
    "decoded_replies",
    "embedded_config",
    "encode_payload",
    "error_reply",
    "free_port",
    "linked",
    "loopback",
    "msgpack_decoder",
    "open_session",
    "peer_config",
    "router_config",
    "rpc_handler",
    "run_until_signal",
    "session_config",
    "stop_on_signals",
    "uses_session_env",
    "validate_chunk",
    "validate_hand_id",
    "wire_format",
]
