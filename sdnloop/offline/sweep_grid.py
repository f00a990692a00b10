"""The sweep grammar: which scenario parameters vary, over which values, and how a point is built.

One ``--param NAME=VALUES`` per swept parameter; the grid is their Cartesian product::

    VALUES = START:STOP:COUNT         COUNT evenly spaced values, both ends included
           | START:STOP:COUNT:log     COUNT log-spaced values (START, STOP > 0)
           | V1,V2,...                an explicit list (a single value is a one-point list)

    NAME   = h | d | m | A | B        sampling period, application time (periods; 'auto' picks the d
                                      with the widest margin p_max - p), flows, scalar plant
           | rbar                     total exponential rate: m flows 'exp:rate=rbar/m' (H5, Theorem 2)
           | rate | loss | shift ...  that parameter of every flow's delay spec
           | correlation              every flow's delay correlation (sdnloop.impairments)
           | duplicate | reorder      every flow's duplication / reordering probability
           | link_rate                every flow's link rate (bytes per model second)
           | loss_model.r ...         that parameter of every flow's loss model (gemodel, state)
           | flow2.rate ...           any of these for one flow (flows count from 1)

``d`` and ``m`` take whole numbers. ``m`` copies the first flow's spec, before the rates are set.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np

from sdnloop.errors import InputError
from sdnloop.scenario import Scenario, scenario_from_dict

_SCALAR_NAMES = ("h", "d", "m", "A", "B", "rbar")
_FLOW_PARAM = re.compile(r"^flow(\d+)\.([a-z_]+(?:\.[a-z0-9_]+)?)$")
_ANY_PARAM = re.compile(r"^[a-z_]+(?:\.[a-z0-9_]+)?$")
# the order in which swept values are applied to a scenario: flows first, then the rest
_ORDER = {"m": 0, "rbar": 1}


@dataclass(frozen=True)
class SweepParam:
    name: str
    values: tuple[Any, ...]


def parse_param(text: str) -> SweepParam:
    """``NAME=VALUES`` -> :class:`SweepParam`; :class:`InputError` names what is wrong."""
    name, eq, spec = text.partition("=")
    name, spec = name.strip(), spec.strip()
    if not eq or not name or not spec:
        raise InputError(f"--param: expected NAME=VALUES like h=0.1:1.0:10 or rate=0.2,0.5, got {text!r}")
    if not (name in _SCALAR_NAMES or _FLOW_PARAM.match(name) or _ANY_PARAM.match(name)):
        raise InputError(f"--param {name}: expected h, d, m, A, B, rbar, a delay parameter like rate, "
                         "or flowI.PARAM like flow1.rate")
    if name == "d" and spec == "auto":
        return SweepParam(name, ("auto",))
    values = _parse_values(name, spec)
    if name in ("d", "m"):
        if not all(float(v).is_integer() and v >= 1 for v in values):
            raise InputError(f"--param {name}: expected whole numbers >= 1, got {spec!r}")
        values = tuple(dict.fromkeys(int(v) for v in values))
    elif name in ("h", "rbar") and not all(v > 0 for v in values):
        raise InputError(f"--param {name}: expected values > 0, got {spec!r}")
    return SweepParam(name, tuple(values))


def _parse_values(name: str, spec: str) -> tuple[float, ...]:
    where = f"--param {name}"
    parts = spec.split(":")
    try:
        if len(parts) == 1:
            values = tuple(float(v) for v in spec.split(","))
        elif len(parts) in (3, 4):
            start, stop = float(parts[0]), float(parts[1])
            count = int(parts[2])
            if count < 1:
                raise InputError(f"{where}: COUNT: expected a whole number >= 1, got {parts[2]!r}")
            if len(parts) == 4:
                if parts[3] != "log":
                    raise InputError(f"{where}: expected START:STOP:COUNT[:log], got {spec!r}")
                if start <= 0 or stop <= 0:
                    raise InputError(f"{where}: log spacing needs START, STOP > 0, got {spec!r}")
                values = tuple(np.geomspace(start, stop, count).tolist())
            else:
                values = tuple(np.linspace(start, stop, count).tolist())
        else:
            raise InputError(f"{where}: expected START:STOP:COUNT[:log] or V1,V2,..., got {spec!r}")
    except ValueError:
        raise InputError(f"{where}: expected numbers in START:STOP:COUNT[:log] or V1,V2,..., "
                         f"got {spec!r}") from None
    if not all(math.isfinite(v) for v in values):
        raise InputError(f"{where}: expected finite numbers, got {spec!r}")
    return values


def grid(params: list[SweepParam]) -> list[dict[str, Any]]:
    """Every combination, as ``{name: value}`` dicts (the first parameter varies slowest)."""
    names = [p.name for p in params]
    if len(set(names)) != len(names):
        raise InputError(f"--param: each name at most once, got {', '.join(names)}")
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(p.values for p in params))]


def _spec_with(spec: str, param: str, value: float, where: str, optional: tuple[str, ...] = ("loss",)) -> str:
    kind, _, rest = spec.partition(":")
    items = dict(item.split("=", 1) for item in rest.split(",") if item)
    if param not in items and param not in optional:
        raise InputError(f"{where}: the flow's {spec!r} has no parameter {param!r}")
    items[param] = repr(float(value))
    return kind + ":" + ",".join(f"{k}={v}" for k, v in items.items())


#: Swept flow fields that are numbers of their own (sdnloop.impairments), not delay-spec parameters.
_FLOW_FIELDS = ("correlation", "duplicate", "reorder", "link_rate")


def _flow_with(flow: dict[str, Any], param: str, value: float, where: str) -> dict[str, Any]:
    """A flow (its scenario fields) with one swept parameter set."""
    if param in _FLOW_FIELDS:
        return {**flow, param: float(value)}
    if param.startswith("loss_model."):
        if not flow.get("loss_model"):
            raise InputError(f"{where}: the flow has no loss_model to vary")
        return {**flow, "loss_model": _spec_with(flow["loss_model"], param.split(".", 1)[1], value, where,
                                                 optional=("bad", "good", "p32", "p23", "p14"))}
    return {**flow, "delay": _spec_with(flow["delay"], param, value, where)}


def apply_point(base: Scenario, point: dict[str, Any]) -> Scenario:
    """The scenario at one grid point (``d = 'auto'`` is left to the caller: it needs the design)."""
    raw = base.model_dump()
    flows: list[dict[str, Any]] = list(raw["flows"])
    for name in sorted(point, key=lambda n: _ORDER.get(n, 2)):
        value = point[name]
        where = f"--param {name}"
        if name == "m":
            flows = [flows[0]] * int(value)
        elif name == "rbar":
            flows = [{**f, "delay": f"exp:rate={float(value) / len(flows)!r}"} for f in flows]
        elif name in ("h",):
            raw["h"] = float(value)
        elif name == "d":
            if value != "auto":
                raw["d"] = int(value)
        elif name in ("A", "B"):
            if base.n != 1 or (name == "B" and base.q != 1):
                raise InputError(f"{where}: only for a scalar plant (n = q = 1)")
            raw[name] = [[float(value)]]
        elif (m := _FLOW_PARAM.match(name)) is not None:
            i = int(m.group(1))
            if not 1 <= i <= len(flows):
                raise InputError(f"{where}: flow {i} does not exist (the scenario has {len(flows)})")
            flows[i - 1] = _flow_with(flows[i - 1], m.group(2), value, where)
        else:
            flows = [_flow_with(f, name, value, where) for f in flows]
    raw["flows"] = flows
    return scenario_from_dict(raw)
