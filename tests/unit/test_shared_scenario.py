"""sdnloop.shared_scenario: several loops over shared links, read and checked; every fault one line
naming the field (InputError, exit 2 from the command line, no traceback)."""

from __future__ import annotations

import json

import pytest
from fuzzing import FUZZ
from helpers import ROOT
from hypothesis import given
from hypothesis import strategies as st

from sdnloop.app.cli import main
from sdnloop.errors import InputError
from sdnloop.shared_scenario import (
    OnOffCross,
    is_shared_scenario,
    load_shared_scenario,
    shared_scenario_from_dict,
    shared_scenario_toml,
)

EXAMPLE = ROOT / "examples" / "shared.toml"
PAPER = str(ROOT / "examples" / "paper-stable.toml")


def _raw(**over) -> dict:
    raw = {"links": [{"name": "core", "rate": 1000.0, "queue": 4}],
           "loops": [{"scenario": PAPER, "loop": f"loop{c}", "routes": [["core"], []]} for c in "ABC"]}
    raw.update(over)
    return raw


def test_the_example_has_three_loops_over_one_link_each_its_own_id_seed_and_x0():
    sh = load_shared_scenario(EXAMPLE)
    assert is_shared_scenario(EXAMPLE) and not is_shared_scenario(PAPER)
    assert sh.n_loops >= 3 and [s.name for s in sh.links] == ["core"]
    ids = [sc.run.loop for sc in sh.scenarios]
    assert ids == ["loopA", "loopB", "loopC"]
    assert len({sc.run.seed for sc in sh.scenarios}) == 3 and len({tuple(sc.x0) for sc in sh.scenarios}) == 3
    assert isinstance(sh.links[0].cross, OnOffCross)
    assert all(entry.routes[0] == ["core"] for entry in sh.loops)
    # the links carry more than the loops alone: the cross traffic is most of the load
    assert 0.3 < sh.links[0].cross_load < 0.7


def test_a_shared_scenario_written_anywhere_reads_back_as_itself(tmp_path):
    shared = load_shared_scenario(EXAMPLE, {"steps": 17, "seed": 5})
    assert isinstance(shared.links[0].cross, OnOffCross)  # a table inside a table: written inline
    elsewhere = tmp_path / "far" / "away.toml"
    elsewhere.parent.mkdir()
    elsewhere.write_text(shared_scenario_toml(shared), encoding="utf-8")
    again = load_shared_scenario(elsewhere)
    assert is_shared_scenario(elsewhere) and again.base != shared.base
    assert again.model_dump(exclude={"base", "loops"}) == shared.model_dump(exclude={"base", "loops"})
    assert [sc.model_dump() for sc in again.scenarios] == [sc.model_dump() for sc in shared.scenarios]
    assert [e.model_dump(exclude={"scenario"}) for e in again.loops] == [
        e.model_dump(exclude={"scenario"}) for e in shared.loops]


def test_overrides_set_every_loops_steps_and_the_cross_seed():
    sh = load_shared_scenario(EXAMPLE, {"steps": 50, "seed": 9})
    assert sh.run_steps == 50 and {sc.run.steps for sc in sh.scenarios} == {50} and sh.seed == 9


@pytest.mark.parametrize(("change", "message"), [
    (dict(links=[{"name": "core", "rate": -1.0}]), r"^shared scenario: links\.0\.rate: .*greater than 0"),
    (dict(links=[{"name": "core", "rate": 1.0, "cross": {"kind": "wifi"}}]),
     r"^shared scenario: links\.0\.cross: .*'poisson', 'onoff'"),
    (dict(links=[{"name": "core", "rate": 1.0, "cross": {"kind": "poisson", "rate": 1.0}}]),
     r"^shared scenario: links\.0\.cross\.poisson\.bytes: required field is missing"),
    (dict(links=[{"name": "core", "rate": 1.0}, {"name": "core", "rate": 2.0}]),
     r"^shared scenario: links: names must be distinct, core given twice"),
    (dict(links=[{"name": "core", "rate": 1.0, "queue": 2, "speed": 3}]),
     r"^shared scenario: links\.0\.speed: unknown field"),
    (dict(loops=[{"scenario": PAPER, "loop": "a", "routes": [["edge"], []]}]),
     r"^shared scenario: loops\.0\.routes\.0: no link named 'edge' \(links: core\)"),
    (dict(loops=[{"scenario": PAPER, "loop": "a", "routes": [["core"]]}]),
     r"^shared scenario: loops\.0\.routes: expected one list of link names per flow \(2\), got 1"),
    (dict(loops=[{"scenario": PAPER, "loop": "a", "routes": [["core"], []]},
                 {"scenario": PAPER, "loop": "a", "routes": [[], []]}]),
     r"^shared scenario: loops: loop ids must be distinct, a given twice"),
    (dict(loops=[{"scenario": "nowhere.toml", "loop": "a", "routes": [[]]}]),
     r"^shared scenario: loops\.0\.scenario: scenario: no such file"),
    (dict(loops=[{"scenario": PAPER, "loop": "a", "routes": [["core", "core"], []]}]),
     r"^shared scenario: loops\.0\.routes\.0: a flow crosses a link once"),
    (dict(links=[]), r"^shared scenario: links: .*at least 1"),
])
def test_every_fault_is_one_line_naming_the_field(change, message):
    with pytest.raises(InputError, match=message) as info:
        shared_scenario_from_dict(_raw(**change))
    assert "\n" not in str(info.value)


def test_the_loops_must_share_one_time_scale(tmp_path):
    slow = tmp_path / "slow.toml"
    slow.write_text((ROOT / "examples" / "paper-stable.toml").read_text().replace("time_scale = 0.01",
                                                                                 "time_scale = 0.02"))
    raw = _raw()
    raw["loops"][1]["scenario"] = str(slow)
    with pytest.raises(InputError, match=r"^shared scenario: time_scale: the loops share the links' clock"):
        shared_scenario_from_dict(raw)
    raw["time_scale"] = 0.01
    assert shared_scenario_from_dict(raw).run_time_scale == 0.01


def test_a_bad_shared_scenario_exits_2_with_one_line_and_no_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(EXAMPLE.read_text().replace('routes = [["core"], []]', 'routes = [["edge"], []]', 1))
    assert main(["simulate", "--scenario", str(bad), "--runs", "10", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "loops.0.routes.0: no link named 'edge'" in err and "Traceback" not in err


_scalars = (st.none() | st.booleans() | st.integers(-10**6, 10**6) | st.floats(allow_nan=True)
            | st.text(max_size=6))
_values = st.recursive(_scalars, lambda kids: st.lists(kids, max_size=3)
                       | st.dictionaries(st.text(max_size=6), kids, max_size=3), max_leaves=8)
#: Where a value can be replaced: a top-level field, a link's, a loop's.
_PLACES = ([("top", f) for f in ("steps", "time_scale", "seed", "links", "loops", "zzz")]
           + [("link", f) for f in ("name", "rate", "queue", "queue_unit", "propagation", "cross", "zzz")]
           + [("loop", f) for f in ("scenario", "loop", "seed", "x0", "packet_bytes", "routes", "zzz")])


@pytest.mark.slow  # hypothesis examples by the profile of tests/fuzzing.py (SDNLOOP_FUZZ)
@FUZZ
@given(st.sampled_from(_PLACES), _values)
def test_any_value_anywhere_is_accepted_or_one_line_naming_the_shared_scenario(place, value):
    raw = json.loads(json.dumps(_raw()))
    where, name = place
    target = raw if where == "top" else raw["links"][0] if where == "link" else raw["loops"][1]
    target[name] = value
    try:
        shared_scenario_from_dict(raw)
    except InputError as exc:
        assert str(exc).startswith("shared scenario: ") and "\n" not in str(exc)


@pytest.mark.slow  # hypothesis examples by the profile of tests/fuzzing.py (SDNLOOP_FUZZ)
@FUZZ
@given(_values)
def test_any_value_as_a_shared_scenario(raw):
    try:
        shared_scenario_from_dict(raw)
    except InputError as exc:
        assert str(exc).startswith("shared scenario: ") and "\n" not in str(exc)
