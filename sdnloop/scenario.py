"""The scenario: one typed model of a loop (plant, sampling, flows, weights, run timing).

Loaded from TOML (see ``examples/`` and the README), overridden by CLI flags. Every validation
error becomes one line naming the field and the expected form::

    A = [[0.25]]            # a bare number is accepted for a 1x1 matrix
    B = [[1.0]]
    h = 1.0                 # sampling period, model seconds
    d = 2                   # application time d*h, an integer number of periods
    x0 = [2.0]
    Q = [[1.0]]             # optional, default identity; likewise R
    strategy = "zero"       # optional: what a dropout applies, zero, hold or ppc:H=N (sdnloop.strategy)
    [[flows]]
    delay = "exp:rate=0.5"  # see sdnloop.distributions for the spec language
    [run]                   # optional defaults for live runs
    steps = 200
    time_scale = 0.01       # wall seconds per model second
    seed = 1
    [security]              # optional: where the signing keys are (sdnloop keys new DIR)
    keys = "keys"           # a key directory, relative to the scenario; auth = false turns signing off
"""

from __future__ import annotations

import math
import re
import tomllib
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from sdnloop.clock import SPIN_S
from sdnloop.errors import InputError
from sdnloop.matrices import (
    check_positive_definite,
    check_shape,
    parse_matrix,
    parse_vector,
    quiet_float_errors,
)
from sdnloop.realtime import DEFAULT_PRIORITY as DEFAULT_RT_PRIORITY
from sdnloop.realtime import MAX_PRIORITY as MAX_RT_PRIORITY
from sdnloop.strategy import Strategy, parse_strategy
from sdnloop.wire.keys import LOOP_ID_PATTERN

#: Default run.hop_allowance: about the median latency of one Python Zenoh hop on loopback under
#: SCHED_FIFO measured here (61 / 113 / 179 us at p1 / p50 / p90 under three busy loops).
HOP_ALLOWANCE_S = 100e-6

Matrix = list[list[float]]


class Flow(BaseModel):
    """One network flow carrying a copy of every command; ``delay`` is a spec string, and
    ``correlation`` / ``loss_model`` make it bursty, ``reorder`` / ``duplicate`` / ``link_rate`` add
    netem's other impairments, and ``trace`` replays recorded delays instead
    (:mod:`sdnloop.impairments`, :mod:`sdnloop.traces`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    delay: str | None = None
    correlation: float = Field(0.0, ge=0, lt=1, description="copula correlation of consecutive delays")
    loss_model: str | None = Field(None, description="gemodel:p=..,r=.. or state:p13=..,p31=..")
    reorder: float = Field(0.0, ge=0, lt=1, description="probability a copy takes reorder_delay instead")
    reorder_delay: str | None = Field(None, description="the second delay's spec "
                                                         "(netem reorder: const:value=0)")
    duplicate: float = Field(0.0, ge=0, lt=1, description="probability a copy is delivered twice")
    link_rate: float | None = Field(None, gt=0, description="the link's rate, bytes per model second")
    packet_bytes: int | None = Field(None, ge=1, description="bytes of one copy on the link (with rate)")
    trace: str | None = Field(None, description="a CSV of delays or a run log (.mcap) to replay")
    trace_flow: int | None = Field(None, ge=1, description="which flow of a run log to replay")
    trace_loop: bool = Field(True, description="wrap at the trace's end (else later copies are lost)")

    @field_validator("delay", "reorder_delay")
    @classmethod
    def _canonical(cls, v: str | None) -> str | None:
        from sdnloop.distributions import parse_delay  # scipy only once a flow is read

        return None if v is None else parse_delay(v).spec

    @model_validator(mode="after")
    def _one_loss(self) -> Flow:
        self.process  # noqa: B018  (validates the impairments and how they fit together)
        return self

    @cached_property
    def process(self):  # -> sdnloop.impairments.FlowProcess
        """The flow's delays over consecutive copies (i.i.d. unless correlated, bursty or a trace)."""
        from sdnloop.distributions import parse_delay
        from sdnloop.impairments import flow_process
        from sdnloop.traces import load_trace

        trace = None if self.trace is None else load_trace(self.trace, self.trace_flow, self.trace_loop,
                                                            "flow: trace")
        if self.trace is None and self.trace_flow is not None:
            raise InputError("flow: trace_flow: expected together with trace = 'RUN.mcap'")
        return flow_process(None if self.delay is None else parse_delay(self.delay), self.correlation,
                            self.loss_model, "flow", reorder=self.reorder, reorder_delay=self.reorder_delay,
                            duplicate=self.duplicate, rate=self.link_rate, packet_bytes=self.packet_bytes,
                            trace=trace)

    @property
    def distribution(self):  # -> sdnloop.distributions.DelayDistribution
        """The law of the flow's first arrival F_i (with a loss model: its stationary loss; with a
        duplicate: its second chance), what the design uses."""
        return self.process.marginal

    @property
    def label(self) -> str:
        """The flow in reports: its delay spec, or its trace."""
        return self.delay if self.delay is not None else self.process.spec


class RunSettings(BaseModel):
    """Defaults for live runs and simulations; CLI flags override them."""

    model_config = ConfigDict(extra="forbid")
    steps: int = Field(default=200, ge=1)
    time_scale: float = Field(default=0.01, gt=0, description="wall seconds per model second")
    seed: int = Field(default=1, ge=0, description="seeds the delay draws and the plant noise")
    loop: str = Field(default="loop1", pattern=LOOP_ID_PATTERN)
    process_noise: float = Field(default=0.0, ge=0,
                                 description="std of the plant's process noise per sample")
    start_delay: float = Field(default=1.0, ge=0, description="wall seconds from the start handshake to t0")
    spin: float = Field(default=SPIN_S, ge=0, le=0.01, description=(
        "wall seconds the actuator and the shapers busy-wait before each deadline: precise timing, "
        "at a CPU cost"))
    log_batch: float = Field(default=0.25, gt=0, le=1.0, description=(
        "wall seconds a service gathers log records per message; a killed service loses at most this"))
    hop_allowance: float = Field(default=HOP_ALLOWANCE_S, ge=0, le=0.01, description=(
        "wall seconds a shaper releases a copy early: the latency of the hop to the actuator"))
    watchdog: int = Field(default=10, ge=0, description=(
        "consecutive dropouts after which the actuator raises its alarm and applies safe_input "
        "(0 = no watchdog)"))
    safe_input: list[float] | None = Field(default=None, description=(
        "what the actuator applies once the watchdog fired, one number per input (default: zero)"))
    rt_priority: int = Field(default=DEFAULT_RT_PRIORITY, ge=0, le=MAX_RT_PRIORITY, description=(
        "SCHED_FIFO priority (2..49) of the loop's services where the OS permits it; 0 = normal scheduling"))

    @field_validator("rt_priority")
    @classmethod
    def _rt_priority_not_background(cls, v: int) -> int:
        if v == 1:
            raise ValueError("expected 0 (off) or 2..49: priority 1 is the log threads' own")
        return v


class SecuritySettings(BaseModel):
    """Who may speak on each channel: the key directory (``sdnloop.wire.keyfiles``; the keys
    themselves are never stored in the log)."""

    model_config = ConfigDict(extra="forbid")
    keys: str | None = Field(default=None, description="the key directory (relative to the scenario): "
                                                       "this host's role keys and the keyring")
    auth: bool = Field(default=True,
                       description="sign and verify control packets; false turns it off explicitly")


class Scenario(BaseModel):
    """A plant ``dx/dt = A x + B u`` sampled every ``h``, ``m`` flows, application time ``d h``."""

    model_config = ConfigDict(extra="forbid")
    A: Matrix
    B: Matrix
    h: float = Field(gt=0)
    d: int = Field(ge=1)
    x0: list[float] | None = None
    Q: Matrix | None = None
    R: Matrix | None = None
    strategy: str = Field(default="zero", description="what the actuator applies on a dropout: zero (the "
                          "paper's), hold (the last applied input) or ppc:H=N (the buffered prediction)")
    flows: list[Flow] = Field(min_length=1)
    run: RunSettings = Field(default_factory=RunSettings)
    security: SecuritySettings = Field(default_factory=SecuritySettings)

    @field_validator("A", "B", "Q", "R", mode="before")
    @classmethod
    def _matrix(cls, v: Any, info) -> Matrix | None:
        if v is None:
            return None
        return parse_matrix(v, info.field_name).tolist()

    @field_validator("x0", mode="before")
    @classmethod
    def _vector(cls, v: Any) -> list[float] | None:
        if v is None:
            return None
        return parse_vector(v, "x0").tolist()

    @field_validator("strategy", mode="before")
    @classmethod
    def _strategy(cls, v: Any) -> str:
        try:
            return parse_strategy(v).spec
        except InputError as exc:
            raise ValueError(str(exc)) from None

    @field_validator("h")
    @classmethod
    def _finite_h(cls, v: float) -> float:
        if not math.isfinite(v):
            raise ValueError("expected a finite number > 0")
        return v

    @model_validator(mode="after")
    def _dimensions(self) -> Scenario:
        a = np.array(self.A)
        check_shape(a, "A", square=True)
        n = a.shape[0]
        check_shape(np.array(self.B), "B", rows=n)
        _check_sampling(a, np.array(self.B), self.h)
        q = np.array(self.B).shape[1]
        if self.x0 is None:
            self.x0 = [0.0] * n
        parse_vector(self.x0, "x0", length=n)
        if self.run.safe_input is not None:
            parse_vector(self.run.safe_input, "run.safe_input", length=q)
        if self.Q is None:
            self.Q = np.eye(n).tolist()
        if self.R is None:
            self.R = np.eye(q).tolist()
        check_shape(np.array(self.Q), "Q", rows=n, cols=n)
        check_positive_definite(np.array(self.Q), "Q")
        check_shape(np.array(self.R), "R", rows=q, cols=q)
        check_positive_definite(np.array(self.R), "R")
        for i, flow in enumerate(self.flows):
            flow.process.check_period(self.h, f"flows.{i}")
        return self

    # numpy views, for the numerics
    @property
    def n(self) -> int:
        return len(self.A)

    @property
    def q(self) -> int:
        return len(self.B[0])

    @property
    def m(self) -> int:
        return len(self.flows)

    @property
    def dropout_strategy(self) -> Strategy:
        """:attr:`strategy` as a :class:`sdnloop.strategy.Strategy`."""
        return parse_strategy(self.strategy)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.array(getattr(self, k), dtype=float) for k in ("A", "B", "Q", "R", "x0")}

    def distributions(self) -> list:
        return [f.distribution for f in self.flows]

    def processes(self) -> list:
        """Each flow's delays over consecutive copies (:class:`sdnloop.impairments.FlowProcess`)."""
        return [f.process for f in self.flows]


def _check_sampling(a: np.ndarray, b: np.ndarray, h: float) -> None:
    """Every command and service samples the plant (``e^(A h)``); a plant and period whose sampled
    matrices overflow are refused here, once, as one line naming A and h, with the library's
    overflow warnings silenced (the result is checked for finiteness instead)."""
    with quiet_float_errors():
        # ||e^M|| <= e^||M|| for M = [[A, B], [0, 0]] h, whose exponential holds A_h and B_h: below
        # e^700 (1e304) nothing can overflow, and the exact test (a matrix exponential) is skipped
        if h * max(np.abs(a).sum(axis=0).max(), np.abs(b).sum(axis=0).max()) <= 700.0:
            return
        # scipy.linalg only for the exact test: a service that never samples the plant needs none of it
        from sdnloop.discretize import discretize

        discretize(a, b, h)  # one line naming A (or B) and h when a sampled matrix overflows


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Read a TOML scenario file, apply ``overrides`` (dotted keys like ``run.steps``), validate."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"scenario: no such file {str(p)!r}") from None
    except IsADirectoryError:
        raise InputError(f"scenario: {str(p)!r} is a directory, expected a TOML file") from None
    except UnicodeDecodeError:
        raise InputError(f"scenario: {str(p)!r} is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"scenario: {str(p)!r} is not valid TOML ({exc})") from None
    _resolve_sample_files(raw, p.parent)
    _resolve_key_file(raw, p.parent)
    return scenario_from_dict(raw, overrides)


def _resolve_sample_files(raw: dict[str, Any], base: Path) -> None:
    """Make ``empirical:file=`` and ``trace`` paths relative to the scenario file, not the working
    directory."""
    flows = raw.get("flows")
    if not isinstance(flows, list):
        return
    for flow in flows:
        trace = flow.get("trace") if isinstance(flow, dict) else None
        if isinstance(trace, str) and trace and not Path(trace).is_absolute():
            flow["trace"] = str((base / trace).resolve())
        spec = flow.get("delay") if isinstance(flow, dict) else None
        if not isinstance(spec, str) or not spec.strip().lower().startswith("empirical"):
            continue

        def absolute(match: re.Match[str]) -> str:
            path = Path(match.group(2).strip())
            return match.group(1) + str(path if path.is_absolute() else (base / path).resolve())

        flow["delay"] = re.sub(r"(file\s*=\s*)([^,]+)", absolute, spec)


def _resolve_key_file(raw: dict[str, Any], base: Path) -> None:
    """A key directory named in the scenario is relative to the scenario file."""
    sec = raw.get("security")
    if not isinstance(sec, dict):
        return
    keys = sec.get("keys")
    if isinstance(keys, str) and keys:
        path = Path(keys)
        sec["keys"] = str(path if path.is_absolute() else (base / path).resolve())


def scenario_from_dict(raw: dict[str, Any], overrides: dict[str, Any] | None = None) -> Scenario:
    """Validate a mapping as a :class:`Scenario`; errors become one :class:`InputError` line."""
    if not isinstance(raw, dict):
        raise InputError(f"scenario: expected a table of fields (A, B, h, d, flows, ...), "
                         f"got {type(raw).__name__}")
    data = dict(raw)
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        target = data
        *parents, last = key.split(".")
        for part in parents:
            target = target.setdefault(part, {})
            if not isinstance(target, dict):
                raise InputError(f"scenario: {part}: expected a table")
        target[last] = value
    try:
        return Scenario.model_validate(data)
    except ValidationError as exc:
        raise InputError(format_validation_error(exc, "scenario")) from None
    except InputError as exc:  # raised inside a validator with its own message
        raise InputError(f"scenario: {exc}") from None


def format_validation_error(exc: ValidationError, what: str) -> str:
    """One line: ``what: field.path: message; other.field: message``."""
    parts = []
    for err in exc.errors(include_url=False):
        loc = ".".join(str(x) if str(x).isprintable() else repr(x) for x in err["loc"])  # keys may be odd
        msg = err["msg"]
        for prefix in ("Value error, ", "Assertion failed, "):
            msg = msg.removeprefix(prefix)
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        elif err["type"] == "missing":
            msg = "required field is missing"
        if loc and msg.startswith(f"{loc}: "):  # our validators already name the field
            msg = msg[len(loc) + 2:]
        parts.append(f"{loc}: {msg}" if loc else msg)
    return f"{what}: " + "; ".join(parts)


def scenario_toml(sc: Scenario) -> str:
    """A scenario as TOML (numbers, lists, strings; [run] and [[flows]] tables): what
    :func:`load_scenario` reads back as the same scenario."""
    return toml_text(sc.model_dump(mode="json"))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):  # inside a table: an inline table
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items() if x is not None) + " }"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def toml_text(raw: dict[str, Any]) -> str:
    """A mapping of JSON values as TOML that :mod:`tomllib` reads back as the same mapping (None
    left out): plain keys first, then each mapping as a ``[table]``, each list of mappings as
    ``[[tables]]`` (a mapping inside one as an inline table)."""

    def is_tables(v) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)

    # plain keys first (TOML puts every key after a [table] header into that table)
    lines = [f"{k} = {_toml_value(v)}" for k, v in raw.items()
             if v is not None and not isinstance(v, dict) and not is_tables(v)]
    for k, v in raw.items():
        if isinstance(v, dict):
            lines.append(f"[{k}]")
            lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in v.items() if vv is not None]
        elif is_tables(v):
            for item in v:
                lines.append(f"[[{k}]]")
                lines += [f"{kk} = {_toml_value(vv)}" for kk, vv in item.items() if vv is not None]
    return "\n".join(lines) + "\n"
