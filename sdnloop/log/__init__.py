"""The MCAP run log: the contract (topics, records, schemas), the writer, the reader, recovery.

A run log is the paper's loop (Section III-A, Fig. 2) as it happened, one MCAP file per run;
``docs/log-format.md`` describes the format for people and other programs.
"""

from sdnloop.log.contract import (
    TOPIC_APPLY,
    TOPIC_ARRIVAL,
    TOPIC_COMMAND,
    TOPIC_EVENT,
    TOPIC_LOG_REJECT,
    TOPIC_META,
    TOPIC_REJECT,
    TOPIC_STATE,
    ActuatorApply,
    ActuatorArrival,
    ActuatorReject,
    ControllerCommand,
    FlowShaped,
    LogEnvelope,
    PlantState,
    RunEvent,
    RunMeta,
    Sequencer,
    decode_envelope,
    encode_envelope,
    flow_of_topic,
    flow_topic,
    make_meta,
    model_for_topic,
    parse_record,
    software_versions,
)
from sdnloop.log.reader import RunLog, TopicLog, read_run
from sdnloop.log.recover import recover
from sdnloop.log.writer import RunLogWriter, wall_ns

__all__ = [
    "TOPIC_APPLY",
    "TOPIC_ARRIVAL",
    "TOPIC_COMMAND",
    "TOPIC_EVENT",
    "TOPIC_LOG_REJECT",
    "TOPIC_META",
    "TOPIC_REJECT",
    "TOPIC_STATE",
    "ActuatorApply",
    "ActuatorArrival",
    "ActuatorReject",
    "ControllerCommand",
    "FlowShaped",
    "LogEnvelope",
    "PlantState",
    "RunEvent",
    "RunLog",
    "RunLogWriter",
    "RunMeta",
    "Sequencer",
    "TopicLog",
    "decode_envelope",
    "encode_envelope",
    "flow_of_topic",
    "flow_topic",
    "make_meta",
    "model_for_topic",
    "parse_record",
    "read_run",
    "recover",
    "software_versions",
    "wall_ns",
]
