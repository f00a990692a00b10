"""Several loops over shared links: one typed model (:class:`SharedScenario`), read from TOML.

A flow of a loop that names links crosses them in turn before its own delay: its copy of ``u_k``,
sent at ``kh``, waits and is sent on each link (:mod:`pathsim.link`: a FIFO queue of bounded length
in front of a server of ``rate`` bytes per model second, with the link's own cross traffic), then
takes its flow's own draw ``d_k^i``. So its delay is ``d_k^i`` plus its time on the links, and the
copies of every loop crossing a link queue behind each other. Every validation error is one line
naming the field and the expected form::

    steps = 400                     # optional: every loop's run.steps
    time_scale = 0.01               # optional: every loop's run.time_scale (one clock for the links)
    seed = 1                        # seeds the links' cross traffic
    [[links]]
    name = "core"
    rate = 1000.0                   # bytes per model second
    queue = 8                       # room for 8 waiting packets beside the one in service (tail drop)
    queue_unit = "packets"          # or "bytes"
    propagation = 0.0               # model seconds, optional
    cross = { kind = "poisson", rate = 2.0, bytes = 100 }
    # or { kind = "onoff", on = 0.5, off = 1.5, rate = 8.0, bytes = 100 }: bursts
    [[loops]]
    scenario = "paper-stable.toml"  # a loop scenario (relative to this file)
    loop = "loopA"                  # its loop id, distinct per loop
    seed = 1                        # optional: its run.seed (its flows' delays)
    x0 = [2.0]                      # optional
    packet_bytes = 100              # bytes of one copy on a link
    routes = [["core"], []]         # per flow, the links it crosses, in order
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sdnloop.errors import InputError
from sdnloop.scenario import Scenario, format_validation_error, load_scenario, toml_text
from sdnloop.wire.keys import LOOP_ID_PATTERN


class PoissonCross(BaseModel):
    """Cross packets of ``bytes`` bytes at Poisson instants, ``rate`` a model second."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["poisson"]
    rate: float = Field(gt=0, allow_inf_nan=False, description="cross packets per model second")
    bytes: int = Field(ge=1, description="bytes of one cross packet")


class OnOffCross(BaseModel):
    """Bursts: on periods (mean ``on`` model s) sending ``rate`` packets a second, off ones silent."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["onoff"]
    on: float = Field(gt=0, allow_inf_nan=False, description="mean on period, model seconds")
    off: float = Field(gt=0, allow_inf_nan=False, description="mean off period, model seconds")
    rate: float = Field(gt=0, allow_inf_nan=False, description="packets per model second while on")
    bytes: int = Field(ge=1, description="bytes of one cross packet")


class LinkSpec(BaseModel):
    """One shared link: its rate, its waiting room and its cross traffic (:class:`pathsim.link.Link`)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str = Field(pattern=r"^[A-Za-z][A-Za-z0-9_]{0,31}$",
                      description="letters, digits and _, starting with a letter")
    rate: float = Field(gt=0, allow_inf_nan=False, description="bytes per model second")
    queue: int | None = Field(None, ge=0, description="packets (or bytes) that may wait; none: unbounded")
    queue_unit: Literal["packets", "bytes"] = "packets"
    propagation: float = Field(0.0, ge=0, allow_inf_nan=False, description="model seconds")
    cross: Annotated[PoissonCross | OnOffCross, Field(discriminator="kind")] | None = None

    @property
    def cross_load(self) -> float:
        """The cross traffic's share of the link's rate."""
        if self.cross is None:
            return 0.0
        mean = self.cross.rate if isinstance(self.cross, PoissonCross) else \
            self.cross.rate * self.cross.on / (self.cross.on + self.cross.off)
        return mean * self.cross.bytes / self.rate


class LoopEntry(BaseModel):
    """One loop: a loop scenario, its id and seed, and the links each of its flows crosses."""

    model_config = ConfigDict(extra="forbid")
    scenario: str = Field(description="a loop scenario TOML, relative to the shared scenario")
    loop: str = Field(pattern=LOOP_ID_PATTERN)
    seed: int | None = Field(None, ge=0)
    x0: list[float] | None = None
    packet_bytes: int = Field(100, ge=1, description="bytes of one command copy on a link")
    routes: list[list[str]] = Field(description="per flow, the names of the links it crosses, in order")


class SharedScenario(BaseModel):
    """``loops`` (each a validated :class:`sdnloop.scenario.Scenario`) whose flows cross ``links``."""

    model_config = ConfigDict(extra="forbid")
    steps: int | None = Field(None, ge=1)
    time_scale: float | None = Field(None, gt=0, allow_inf_nan=False)
    seed: int = Field(1, ge=0, description="seeds the links' cross traffic")
    links: list[LinkSpec] = Field(min_length=1)
    loops: list[LoopEntry] = Field(min_length=1)
    base: str = Field(".", description="the folder loop scenarios are read from (the file's own)")
    # the loops' scenarios, read and checked once
    scenarios: list[Scenario] = Field(default_factory=list, exclude=True)

    @model_validator(mode="after")
    def _names(self) -> SharedScenario:
        names = [link.name for link in self.links]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise ValueError(f"links: names must be distinct, {', '.join(twice)} given twice")
        ids = [entry.loop for entry in self.loops]
        twice = sorted({n for n in ids if ids.count(n) > 1})
        if twice:
            raise ValueError(f"loops: loop ids must be distinct, {', '.join(twice)} given twice")
        for i, entry in enumerate(self.loops):
            for j, route in enumerate(entry.routes):
                for name in route:
                    if name not in names:
                        raise ValueError(f"loops.{i}.routes.{j}: no link named {name!r} "
                                         f"(links: {', '.join(names)})")
                if len(set(route)) != len(route):
                    raise ValueError(f"loops.{i}.routes.{j}: a flow crosses a link once, got {route}")
        return self

    @property
    def n_loops(self) -> int:
        return len(self.loops)

    def link(self, name: str) -> LinkSpec:
        return next(link for link in self.links if link.name == name)

    def load_loops(self) -> None:
        """Read every loop's scenario with its overrides; check each route list against its flows."""
        out = []
        for i, entry in enumerate(self.loops):
            path = Path(entry.scenario)
            overrides = {"run.loop": entry.loop, "run.seed": entry.seed, "x0": entry.x0,
                         "run.steps": self.steps, "run.time_scale": self.time_scale}
            try:
                sc = load_scenario(path if path.is_absolute() else Path(self.base) / path, overrides)
            except InputError as exc:
                raise InputError(f"shared scenario: loops.{i}.scenario: {exc}") from None
            if len(entry.routes) != sc.m:
                raise InputError(f"shared scenario: loops.{i}.routes: expected one list of link names "
                                 f"per flow ({sc.m}), got {len(entry.routes)}")
            out.append(sc)
        scales = {sc.run.time_scale for sc in out}
        if len(scales) > 1:
            raise InputError("shared scenario: time_scale: the loops share the links' clock, so they "
                             f"run at one time_scale; their scenarios give {sorted(scales)} (set time_scale)")
        steps = {sc.run.steps for sc in out}
        if len(steps) > 1:
            raise InputError(f"shared scenario: steps: expected one number of steps for every loop, "
                             f"their scenarios give {sorted(steps)} (set steps)")
        self.scenarios = out

    @property
    def run_steps(self) -> int:
        return self.scenarios[0].run.steps

    @property
    def run_time_scale(self) -> float:
        return self.scenarios[0].run.time_scale


def load_shared_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> SharedScenario:
    """Read a shared scenario's TOML, apply ``overrides`` (``steps``, ``seed``, ``time_scale``),
    validate it and its loops' scenarios (:class:`InputError`, one line, on any fault)."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"shared scenario: no such file {str(p)!r}") from None
    except (IsADirectoryError, UnicodeDecodeError):
        raise InputError(f"shared scenario: {str(p)!r} is not a UTF-8 TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"shared scenario: {str(p)!r} is not valid TOML ({exc})") from None
    if "base" in raw:
        raise InputError("shared scenario: base: unknown field")
    raw["base"] = str(p.resolve().parent)
    return shared_scenario_from_dict(raw, overrides)


def shared_scenario_from_dict(raw: dict[str, Any], overrides: dict[str, Any] | None = None) -> SharedScenario:
    """Validate a mapping as a :class:`SharedScenario` and read its loops."""
    if not isinstance(raw, dict):
        raise InputError(f"shared scenario: expected a table of fields (links, loops, ...), "
                         f"got {type(raw).__name__}")
    data = {**raw, **{k: v for k, v in (overrides or {}).items() if v is not None}}
    try:
        shared = SharedScenario.model_validate(data)
    except ValidationError as exc:
        raise InputError(format_validation_error(exc, "shared scenario")) from None
    shared.load_loops()
    return shared


def shared_scenario_toml(shared: SharedScenario) -> str:
    """A shared scenario as TOML that :func:`load_shared_scenario` reads back as the same one,
    wherever the file is written: each loop's scenario path made absolute (from ``base``)."""
    raw = shared.model_dump(mode="json", exclude={"base"})
    for entry in raw["loops"]:
        path = Path(entry["scenario"])
        entry["scenario"] = str(path if path.is_absolute() else (Path(shared.base) / path).resolve())
    return toml_text(raw)


def is_shared_scenario(path: str | Path) -> bool:
    """Whether a scenario file is a shared one (it has ``[[loops]]``), without validating it."""
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return False
    return "loops" in raw
