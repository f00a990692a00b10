"""The loop on the wire: every key expression (:mod:`.keys`), every packet with its one codec
(:mod:`.packets`), and how packets are authenticated (:mod:`.auth`). Log records are not wire
packets: their contract is :mod:`sdnloop.log.contract`."""

from sdnloop.wire.auth import (
    KEY_ENV_VAR,
    check_key,
    compute_mac,
    load_key,
    mac_failure,
    run_key,
    sign,
    verify,
    verify_bytes,
)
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
    start_key,
    state_key,
)
from sdnloop.wire.packets import (
    CONTROL_KEY_ID,
    MAC_BYTES,
    MAX_COUNTER,
    MAX_PAYLOAD_BYTES,
    MAX_VECTOR_LENGTH,
    REASONS,
    ApplyPacket,
    CommandCopy,
    StateSample,
    WireError,
    decode_apply,
    decode_command,
    decode_state,
    encode,
    mac_message,
    pack_apply,
    pack_command,
    pack_start,
    pack_state,
    peek_command,
    unpack_apply,
    unpack_command,
    unpack_start,
    unpack_state,
)

__all__ = [
    "CONTROL_KEY_ID", "KEY_ENV_VAR", "LOOP_ID_PATTERN", "MAC_BYTES", "MAX_COUNTER", "MAX_PAYLOAD_BYTES",
    "MAX_VECTOR_LENGTH", "REASONS", "ApplyPacket", "CommandCopy", "StateSample", "WireError", "alive_all_key",
    "alive_key", "apply_key",
    "check_key", "check_loop", "compute_mac", "decode_apply", "decode_command", "decode_state", "encode",
    "flow_of_key", "flow_rx_all_key", "flow_rx_key", "flow_tx_all_key", "flow_tx_key", "load_key",
    "log_all_key", "log_key", "mac_failure", "mac_message", "pack_apply", "pack_command", "pack_start",
    "pack_state", "peek_command", "run_key", "sign", "start_key", "state_key", "unpack_apply",
    "unpack_command", "unpack_start", "unpack_state", "verify", "verify_bytes",
]
