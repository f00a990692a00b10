"""The loop on the wire: every key expression (:mod:`.keys`), every packet with its one codec
(:mod:`.packets`), how packets are signed and checked (:mod:`.auth`) and the key files
(:mod:`.keyfiles`). The records inside a log batch are not wire packets: their contract is
:mod:`sdnloop.log.contract`."""

from sdnloop.wire.auth import (
    AUTH_REASONS,
    SIGNING_ROLES,
    Identity,
    Keyring,
    Signer,
    Verifier,
    log_context,
    run_context,
    signature_failure,
    start_context,
)
from sdnloop.wire.keyfiles import KEYS_ENV_VAR, KeyMaterial, load_keys, new_keys, retire_key, rotate_key
from sdnloop.wire.keys import (
    LOOP_ID_PATTERN,
    alive_all_key,
    alive_key,
    apply_key,
    check_loop,
    flow_of_key,
    flow_rx_all_key,
    flow_rx_key,
    flow_tx_all_key,
    flow_tx_key,
    log_all_key,
    log_key,
    replay_control_key,
    role_of_source,
    start_key,
    state_key,
)
from sdnloop.wire.packets import (
    MAX_COUNTER,
    MAX_LOG_BYTES,
    MAX_PAYLOAD_BYTES,
    MAX_VECTOR_LENGTH,
    REASONS,
    SIG_BYTES,
    ApplyPacket,
    CommandCopy,
    LogBatchPacket,
    StartAnswer,
    StateSample,
    WireError,
    decode_apply,
    decode_command,
    decode_state,
    encode,
    pack_apply,
    pack_command,
    pack_copies,
    pack_log,
    pack_start,
    pack_state,
    peek_command,
    unpack_apply,
    unpack_command,
    unpack_log,
    unpack_start,
    unpack_state,
)

__all__ = [
    "AUTH_REASONS", "KEYS_ENV_VAR", "LOOP_ID_PATTERN", "MAX_COUNTER", "MAX_LOG_BYTES", "MAX_PAYLOAD_BYTES",
    "MAX_VECTOR_LENGTH", "REASONS", "SIGNING_ROLES", "SIG_BYTES", "ApplyPacket", "CommandCopy", "Identity",
    "KeyMaterial", "Keyring", "LogBatchPacket", "Signer", "StartAnswer", "StateSample", "Verifier",
    "WireError", "alive_all_key", "alive_key", "apply_key", "check_loop", "decode_apply", "decode_command",
    "decode_state", "encode", "flow_of_key", "flow_rx_all_key", "flow_rx_key", "flow_tx_all_key",
    "flow_tx_key", "load_keys", "log_all_key", "log_context", "log_key", "new_keys", "pack_apply",
    "pack_command", "pack_copies", "pack_log", "pack_start", "pack_state", "peek_command",
    "replay_control_key", "retire_key", "role_of_source", "rotate_key", "run_context", "signature_failure",
    "start_context", "start_key", "state_key", "unpack_apply", "unpack_command", "unpack_log",
    "unpack_start", "unpack_state",
]
