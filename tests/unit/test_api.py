"""The Python API (:mod:`sdnloop.api`, re-exported by :mod:`sdnloop`): the loop from a file or from
Python (python-control systems too), its design, a simulation, a sweep, a log and its verdict."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import control
import numpy as np
import pytest

import sdnloop
from controller.design.loop_design import design_loop
from sdnloop.errors import InputError, LogError, MissingDependency, SdnloopError, require
from sdnloop.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "examples" / "paper-stable.toml"
#: the paper's example (Section IV): p = e^{-rbar d h} = e^{-2}
P_PAPER = math.exp(-2.0)


def paper_loop(**kw) -> sdnloop.Loop:
    return sdnloop.Loop(plant=([[0.25]], [[1.0]]), h=1.0, d=2, flows=[sdnloop.Exp(0.5)] * 2, x0=[2.0], **kw)


def test_the_package_names_every_api_name_and_imports_no_numerics_until_one_is_used():
    for name in sdnloop.__all__:
        assert getattr(sdnloop, name) is not None
    assert (ROOT / "sdnloop" / "py.typed").exists()
    code = "import sys, sdnloop; print('numpy' in sys.modules, 'sdnloop.api' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False", "False"]
    with pytest.raises(AttributeError, match="no attribute 'Lopo'"):
        sdnloop.Lopo  # noqa: B018


def test_a_command_of_one_call_imports_that_calls_module_only():
    """``sdnloop.api`` loads each name from its module on first use: the theory's calls (``sdnloop
    bounds``) do not import the live run, the logs or the simulators."""
    import sdnloop.api

    assert set(sdnloop.api._HOMES) == set(sdnloop.api.__all__)
    # no module of the package bears a name of the API: importing it would put it in the name's place
    assert not set(sdnloop.api.__all__) & {p.stem for p in (ROOT / "sdnloop" / "api").glob("*.py")}
    for name in sdnloop.api.__all__:
        assert getattr(sdnloop.api, name).__name__ == name
    code = ("import sys; from sdnloop.api.theory import bounds; "
            "print(*(m in sys.modules for m in ('sdnloop.api.live', 'sdnloop.api.logs', "
            "'sdnloop.api.shared', 'sdnloop.offline.simulate', 'zenoh', 'mcap')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == ["False"] * 6


def test_the_loop_of_a_scenario_file_designs_as_the_commands_do():
    loop = sdnloop.Loop.from_scenario(PAPER)
    design = loop.design(moments=3)
    reference = design_loop(load_scenario(PAPER))
    assert design.p == pytest.approx(P_PAPER, rel=1e-12)
    assert design.p_max == reference.p_max and design.stabilizable
    np.testing.assert_array_equal(design.K, reference.K)
    assert reference.cost(spread=True).total == pytest.approx(design.J, rel=1e-12)
    assert design.moments is not None and design.moments.shape == (4,)
    assert design.moments[0] == pytest.approx(4.0)  # |x0|^2, x0 = [2]


def test_a_loop_built_in_python_is_the_scenario_files_loop():
    built, read = paper_loop(), sdnloop.Loop.from_scenario(PAPER)
    assert built.scenario.model_dump(exclude={"run"}) == read.scenario.model_dump(exclude={"run"})
    np.testing.assert_allclose(built.design().K, read.design().K, rtol=1e-12)
    assert built.replace(d=3).d == 3 and built.d == 2
    assert sdnloop.Loop.from_scenario(PAPER, run__steps=7).scenario.run.steps == 7


def test_flows_may_be_delay_laws_specs_or_tables():
    loop = sdnloop.Loop(plant=([[0.25]], [[1.0]]), h=1.0, d=2,
                        flows=[sdnloop.Exp(0.5), "exp:rate=0.5", {"delay": "exp:rate=0.5", "duplicate": 0.1}])
    assert [f.delay for f in loop.scenario.flows] == ["exp:rate=0.5"] * 3
    assert loop.scenario.flows[2].duplicate == 0.1


def test_a_continuous_statespace_is_the_pair_a_b():
    sys_c = control.ss([[0.25]], [[1.0]], [[1.0]], [[0.0]])
    loop = sdnloop.Loop(plant=sys_c, h=1.0, d=2, flows=[sdnloop.Exp(0.5)] * 2)
    np.testing.assert_allclose(loop.design().K, paper_loop().design().K, rtol=1e-12)


def test_a_discrete_statespace_is_sampled_at_its_dt_and_comes_back_exactly():
    A = np.array([[0.0, 1.0], [-2.0, -0.3]])
    B = np.array([[0.0], [1.0]])
    sys_d = control.c2d(control.ss(A, B, np.eye(2), np.zeros((2, 1))), 0.5)
    loop = sdnloop.Loop(plant=sys_d, d=1, flows=[sdnloop.Exp(4.0)])
    assert loop.h == 0.5
    np.testing.assert_allclose(loop.scenario.arrays()["A"], A, atol=1e-9)
    design = loop.design()
    np.testing.assert_allclose(design.A_h, sys_d.A, atol=1e-12)
    np.testing.assert_allclose(design.B_h, sys_d.B, atol=1e-12)
    with pytest.raises(InputError, match="h must be that period"):
        sdnloop.Loop(plant=sys_d, h=1.0, d=1, flows=[sdnloop.Exp(4.0)])


def test_a_discrete_plant_no_continuous_plant_samples_is_refused():
    flipped = control.ss([[-0.5]], [[1.0]], [[1.0]], [[0.0]], 1.0)  # e^{Ah} > 0 for every real A
    with pytest.raises(InputError, match="no real continuous-time plant"):
        sdnloop.Loop(plant=flipped, d=1, flows=[sdnloop.Exp(1.0)])


def test_the_closed_loop_comes_back_as_python_control_systems():
    design = paper_loop().design()
    hit, drop = design.closed_loop(), design.closed_loop(dropout=True)
    assert isinstance(hit, control.StateSpace) and hit.dt == 1.0
    assert hit.nstates == 1 + 2 * 1 and hit.ninputs == hit.noutputs == 1  # z = [x, u_{k-2}, u_{k-1}]
    assert max(abs(hit.poles())) < 1  # every command on time: the nominal loop is stable
    # what the mean-square recursion runs on: (1 - p) M_a (x) M_a + p M_0 (x) M_0
    L = (1 - design.p) * np.kron(hit.A, hit.A) + design.p * np.kron(drop.A, drop.A)
    assert max(abs(np.linalg.eigvals(L))) == pytest.approx(design.loop_design.loop_radius(), rel=1e-9)
    plant = design.sampled_plant()
    np.testing.assert_allclose(plant.A, [[math.exp(0.25)]])
    # python-control's convention is u = -K x: with no delay its lqr gives the sign-flipped kind
    assert np.sign(control.dlqr(plant.A, plant.B, np.eye(1), np.eye(1))[0][0, 0]) == -np.sign(design.K[0, 0])


def test_no_gain_no_closed_loop():
    # p = e^{-1} on one flow, p_max = e^{-2 A h} = e^{-2} for a scalar plant
    unstable = sdnloop.Loop(plant=([[1.0]], [[1.0]]), h=1.0, d=2, flows=[sdnloop.Exp(0.5)])
    design = unstable.design()
    assert design.K is None and design.J is None and not design.stabilizable
    with pytest.raises(InputError, match="not stabilizable"):
        design.closed_loop()


def test_bad_input_is_one_input_error_naming_the_field():
    with pytest.raises(InputError, match="d"):
        sdnloop.Loop(plant=([[0.25]], [[1.0]]), h=1.0, d=0, flows=[sdnloop.Exp(0.5)])
    with pytest.raises(InputError, match="h: expected the sampling period"):
        sdnloop.Loop(plant=([[0.25]], [[1.0]]), d=1, flows=[sdnloop.Exp(0.5)])
    with pytest.raises(InputError, match=r"flows\.0: expected a delay law"):
        sdnloop.Loop(plant=([[0.25]], [[1.0]]), h=1.0, d=1, flows=[0.5])
    with pytest.raises(InputError, match=r"plant: expected a control\.StateSpace"):
        sdnloop.Loop(plant="0.25", h=1.0, d=1, flows=[sdnloop.Exp(0.5)])
    with pytest.raises(InputError, match="no such file"):
        sdnloop.Loop.from_scenario(ROOT / "nope.toml")


def test_a_missing_optional_package_is_a_documented_error():
    with pytest.raises(MissingDependency, match="pip install 'sdnloop\\[pandas\\]'") as info:
        require("no_such_module_here", "pandas", "to_pandas")
    assert isinstance(info.value, SdnloopError) and isinstance(info.value, ImportError)


def test_a_simulation_is_seeded_and_tabulated():
    loop = paper_loop()
    a = sdnloop.simulate(loop, runs=200, steps=20, seed=3)
    b = sdnloop.simulate(loop, runs=200, steps=20, seed=3)
    np.testing.assert_array_equal(a.ms, b.ms)
    assert a.runs == 200 and a.steps == 20 and a.ms[0] == pytest.approx(4.0)
    assert a.dropout_rate == pytest.approx(P_PAPER, abs=0.05)
    np.testing.assert_allclose(a.ms_exact, loop.design(moments=20).moments, rtol=1e-12)
    frame = a.to_pandas()
    assert list(frame.columns) == ["ms", "ms_lo", "ms_hi", "ms_exact", "band_trusted"]
    assert len(frame) == 21 and frame.index.name == "k"
    assert a.J_exact == pytest.approx(loop.design(horizon=20).J, rel=1e-9)
    with pytest.raises(InputError, match="--runs"):
        sdnloop.simulate(loop, runs=0, steps=20)


def test_the_cores_engine_gives_the_same_theory():
    sim = sdnloop.simulate(paper_loop(), runs=5, steps=10, seed=1, engine="cores")
    assert sim.summary["engine"] == "cores" and sim.ms[0] == pytest.approx(4.0)


def test_a_simulation_and_a_sweep_plot():
    import matplotlib

    matplotlib.use("Agg")
    sim = sdnloop.simulate(paper_loop(), runs=50, steps=10, seed=1)
    assert sim.plot().get_ylabel() == "E|x_k|^2"
    sw = sdnloop.sweep(paper_loop(), "d", [2, 3], runs=20, steps=20, seed=1)
    assert sw.plot().get_xlabel() == "d"


def test_a_sweep_is_one_row_per_value_with_the_theory():
    sw = sdnloop.sweep(paper_loop(), "d", [1, 2, 3], runs=50, steps=30, seed=1)
    frame = sw.to_pandas()
    assert list(frame["param_d"]) == [1, 2, 3]
    # p = e^{-rbar d h}, rbar = 1; each point's p_max is the design's at its d
    np.testing.assert_allclose(frame["p"], np.exp(-np.array([1.0, 2.0, 3.0])), rtol=1e-9)
    for d, p_max in zip((1, 2, 3), frame["p_max"], strict=True):
        assert p_max == pytest.approx(paper_loop().replace(d=d).design().p_max, rel=1e-9)
    assert list(frame["theory"]) == ["stabilizable"] * 3
    with pytest.raises(InputError, match="nope"):
        sdnloop.sweep(paper_loop(), "nope", [1, 2])


def test_a_log_reads_into_pandas_and_checks(tmp_path):
    from sdnloop.offline.simulate import simulate_log

    path = tmp_path / "run.mcap"
    simulate_log(path, load_scenario(PAPER), 40, 1)
    log = sdnloop.read_log(path)
    states = log.to_pandas("/plant/state")
    assert {"log_time_ns", "source", "k", "x"} <= set(states.columns)
    assert list(states["k"][:3]) == [0, 1, 2] and states["x"][0] == [2.0]
    verdict = sdnloop.check_log(log)
    assert isinstance(verdict, sdnloop.Verdict)
    assert verdict and verdict.ok and not verdict.failed and not verdict.authorship_verified
    assert {c.name for c in verdict.checks} >= {"deadline_rule", "completeness", "stability"}
    assert sdnloop.check_log(path).as_dict()["ok"]
    with pytest.raises(LogError):
        sdnloop.read_log(tmp_path / "missing.mcap")
    with pytest.raises(InputError, match="max_software_late"):
        sdnloop.check_log(log, max_software_late=2.0)


def test_every_public_name_is_documented_and_every_call_says_its_parameters():
    import inspect

    import sdnloop.api

    for name in sdnloop.api.__all__:
        obj = getattr(sdnloop.api, name)
        assert inspect.getdoc(obj), name
        if inspect.isfunction(obj) and len(inspect.signature(obj).parameters) > 1:
            doc = inspect.getdoc(obj) or ""
            assert "Parameters\n----------" in doc and "Returns\n-------" in doc, name
        for attr, member in vars(obj).items() if inspect.isclass(obj) else ():
            if not attr.startswith("_") and (inspect.isfunction(member) or isinstance(member, property)):
                assert inspect.getdoc(member), f"{name}.{attr}"


def test_an_unknown_field_is_refused_not_ignored():
    with pytest.raises(InputError, match="nope: unknown field"):
        sdnloop.Loop.from_scenario(PAPER, nope=1)
    with pytest.raises(InputError, match=r"run\.stepz: unknown field"):
        paper_loop().replace(run__stepz=3)
    with pytest.raises(TypeError):
        sdnloop.Loop(plant=([[0.25]], [[1.0]]), h=1.0, d=2, flows=[sdnloop.Exp(0.5)], hh=1)  # type: ignore[call-arg]


def test_a_discrete_plant_with_no_timebase_takes_h():
    sys_d = control.ss([[1.2840254166877414]], [[1.1361016667509656]], [[1.0]], [[0.0]], True)
    with pytest.raises(InputError, match="unspecified timebase"):
        sdnloop.Loop(plant=sys_d, d=2, flows=[sdnloop.Exp(0.5)] * 2)
    loop = sdnloop.Loop(plant=sys_d, h=1.0, d=2, flows=[sdnloop.Exp(0.5)] * 2)
    np.testing.assert_allclose(loop.scenario.arrays()["A"], [[0.25]], rtol=1e-9)  # e^{0.25} = 1.284...


def test_the_closed_loop_holds_what_the_strategy_holds():
    hold = paper_loop(strategy="hold").design()
    assert hold.closed_loop().nstates == 1 + 2 + 1  # and v_(k-1), the input held


def test_a_progress_line_only_when_asked_for(capsys):
    sdnloop.simulate(paper_loop(), runs=20, steps=5, seed=1)
    sdnloop.sweep(paper_loop(), "d", [2, 3], runs=10, steps=10, seed=1)
    assert capsys.readouterr().err == ""
    sdnloop.simulate(paper_loop(), runs=20, steps=5, seed=1, progress=True)
    sdnloop.sweep(paper_loop(), "d", [2, 3], runs=10, steps=10, seed=1, progress=True)
    err = capsys.readouterr().err
    assert "simulate [" in err and "20/20 runs" in err
    assert "sweep [" in err and "2/2 points, 20/20 runs" in err


# The log's tools: each command is its call, printed (`--json` its result's summary, the text its str)


@pytest.fixture(scope="module")
def virtual_log(tmp_path_factory) -> Path:
    """A run log of the paper's example, 40 periods under the virtual clock (the live loop's cores)."""
    from sdnloop.offline.simulate import simulate_log

    path = tmp_path_factory.mktemp("log") / "run.mcap"
    simulate_log(path, load_scenario(PAPER), 40, 1)
    return path


def command(capsys, *argv: str, out: Path | None = None) -> tuple[int, dict, str]:
    """``sdnloop ARGV OUT --json`` and ``sdnloop ARGV OUT2`` in this process (``OUT2`` beside
    ``OUT``, for the commands that write one): the exit code, the JSON and the text."""
    import json

    from sdnloop.app.cli import main

    outs = ([], []) if out is None else ([str(out)], [str(out.with_name("text-" + out.name))])
    capsys.readouterr()
    code = main([*argv, *outs[0], "--json"])
    payload = json.loads(capsys.readouterr().out)
    assert main([*argv, *outs[1]]) == code
    return code, payload, capsys.readouterr().out.rstrip("\n")


def same_json(value: dict) -> dict:
    import json

    from sdnloop.result import to_json

    return json.loads(to_json(value))


def test_info_is_what_sdnloop_info_prints(virtual_log, capsys):
    about = sdnloop.info(virtual_log)
    assert isinstance(about, sdnloop.LogInfo) and about.complete and about.path == str(virtual_log)
    assert about.records == sum(t.count for t in about.topics.values())
    assert about.topics["/plant/state"].sources == ["plant"] and about.topics["/run/meta"].count == 1
    assert about.steps == {"first_k": 0, "last_k": 42, "model_time_s": 42.0}
    assert about.scenario is not None and about.scenario["d"] == 2 and about.scenario["m"] == 2
    assert about.meta is not None and about.meta["seed"] == 1 and about.seq_gaps == {}
    assert sdnloop.info(sdnloop.read_log(virtual_log)) == about
    table = about.to_pandas()
    assert table.loc["/plant/state", "count"] == about.topics["/plant/state"].count
    code, payload, text = command(capsys, "info", str(virtual_log))
    assert code == 0 and payload == same_json(about.as_dict()) and text == str(about)
    with pytest.raises(LogError):
        sdnloop.info(virtual_log.with_name("missing.mcap"))


def test_plot_log_draws_the_three_figures(virtual_log, tmp_path, capsys):
    figures = sdnloop.plot_log(virtual_log, tmp_path / "figs")
    assert isinstance(figures, sdnloop.LogFigures)
    assert [p.name for p in vars(figures).values()] == ["state.png", "delays.png", "dropouts.png"]
    assert all(p.read_bytes().startswith(b"\x89PNG") for p in vars(figures).values())
    code, payload, text = command(capsys, "plot", str(virtual_log), "--out", out=tmp_path / "again")
    assert code == 0 and payload == {name: str(tmp_path / "again" / f"{name}.png") for name in payload}
    assert list(payload) == ["state", "delays", "dropouts"]
    assert text.splitlines()[0] == f"state: {tmp_path / 'text-again' / 'state.png'}"
    (tmp_path / "taken").write_text("")
    with pytest.raises(InputError, match="figures' directory"):
        sdnloop.plot_log(virtual_log, tmp_path / "taken")


def test_recover_rescues_the_complete_chunks_of_a_cut_log(virtual_log, tmp_path, capsys):
    whole = sdnloop.recover(virtual_log, tmp_path / "copy.mcap")
    assert isinstance(whole, sdnloop.Recovery) and whole.input_complete
    assert whole.records == sdnloop.info(virtual_log).records and whole.lost["truncated_bytes"] == 0
    cut = tmp_path / "cut.mcap"
    data = virtual_log.read_bytes()
    cut.write_bytes(data[: len(data) // 2])  # its one chunk whole, its summary and footer lost
    with pytest.raises(LogError):
        sdnloop.read_log(cut)
    rescued = sdnloop.recover(cut, tmp_path / "fixed.mcap")
    assert not rescued.input_complete and rescued.lost["truncated_bytes"] > 0 and rescued.lost["tail"]
    assert rescued.records == whole.records and rescued.topics == whole.topics
    assert sdnloop.read_log(rescued.fixed).complete
    assert str(rescued).startswith(f"recovered {rescued.records} records from {cut}")
    with pytest.raises(InputError, match="exists"):
        sdnloop.recover(cut, tmp_path / "fixed.mcap")
    code, payload, text = command(capsys, "recover", str(cut), out=tmp_path / "cli.mcap")
    assert code == 0 and payload["records"] == rescued.records and payload["lost"] == same_json(rescued.lost)
    assert text.splitlines()[1:] == str(rescued).splitlines()[1:]


def test_convert_cuts_a_window_and_writes_a_rosbag2(virtual_log, tmp_path, capsys):
    window = sdnloop.convert(virtual_log, tmp_path / "cut.mcap", start=10, end="20k")
    assert isinstance(window, sdnloop.Conversion) and window.to == "mcap"
    states = sdnloop.read_log(window.out).to_pandas("/plant/state")
    assert list(states["k"]) == list(range(10, 20)) and window.topics["/plant/state"] == 10
    merged = sdnloop.convert([window.out, sdnloop.read_log(virtual_log)], tmp_path / "merged.mcap",
                             topics=["/plant/*"])
    assert set(merged.topics) == {"/plant/state"} and merged.inputs == [str(virtual_log), str(window.out)]
    bag = sdnloop.convert(virtual_log, tmp_path / "bag", to="ros2", exclude=["/flow/*"])
    assert bag.to == "ros2" and (bag.out / "metadata.yaml").is_file()
    assert not any(t.startswith("/flow/") for t in bag.topics)
    with pytest.raises(InputError, match="to: expected one of mcap, ros2"):
        sdnloop.convert(virtual_log, tmp_path / "x", to="csv")
    with pytest.raises(InputError, match="exists"):
        sdnloop.convert(virtual_log, window.out)
    code, payload, text = command(capsys, "convert", "--start", "10", "--end", "20k", str(virtual_log),
                                  out=tmp_path / "cli.mcap")
    assert code == 0 and payload["topics"] == window.topics and payload["records"] == window.records
    assert text.splitlines()[1:] == str(window).splitlines()[1:]


def test_resim_re_runs_a_log_with_another_d(virtual_log, tmp_path, capsys):
    again = sdnloop.resim(virtual_log, tmp_path / "same.mcap")
    assert isinstance(again, sdnloop.Resim) and again.d == 2
    assert again.dropout_rate == again.original_dropout_rate  # nothing changed: the same decisions
    other = sdnloop.resim(virtual_log, tmp_path / "d3.mcap", d=3, strategy="hold")
    assert other.d == 3 and other.summary["strategy"] == "hold" and other.p == pytest.approx(math.exp(-3.0))
    assert sdnloop.check_log(other.path).ok
    with pytest.raises(InputError, match="out: the new log must differ"):
        sdnloop.resim(virtual_log, virtual_log)
    with pytest.raises(InputError, match="arrivals"):
        sdnloop.resim(virtual_log, tmp_path / "x.mcap", arrivals="some")
    with pytest.raises(InputError, match="strategy"):
        sdnloop.resim(virtual_log, tmp_path / "x.mcap", strategy="sometimes")
    code, payload, text = command(capsys, "resim", str(virtual_log), "--d", "3", "--strategy", "hold",
                                  "--out", out=tmp_path / "cli.mcap")
    assert code == 0 and payload["dropout_rate"] == other.dropout_rate and payload["K"] == other.K.tolist()
    assert text.splitlines()[1:] == str(other).splitlines()[1:]


def test_importance_sampling_is_the_commands_with_its_tails(capsys):
    import json

    from sdnloop.app.cli import main

    sim = sdnloop.simulate(paper_loop(), runs=2000, steps=40, seed=3, engine="importance", tails=[2.0])
    assert main(["simulate", "--scenario", str(PAPER), "--importance", "--runs", "2000", "--steps", "40",
                 "--seed", "3", "--tail", "2", "--json", "--quiet"]) == 0
    cli = json.loads(capsys.readouterr().out)
    assert sim.summary["ms"] == cli["ms"] and sim.summary["tails"] == cli["tails"]
    assert sim.dropout_rate is None and sim.J is None and sim.J_exact is None
    assert all(sim.summary["band_trusted"]) and sim.ms_lo[40] <= sim.ms_exact[40] <= sim.ms_hi[40]
    table = sim.to_pandas()
    assert list(table.columns) == ["ms", "ms_lo", "ms_hi", "ms_exact", "band_trusted", "ess", "tail_2"]
    assert table["tail_2"][40] == sim.tails[2.0]["mean"][40] > 0
    with pytest.raises(InputError, match=r"tails: .* add engine='importance'"):
        sdnloop.simulate(paper_loop(), runs=10, steps=5, tails=[2.0])
    with pytest.raises(InputError, match="zero strategy"):
        sdnloop.simulate(paper_loop(strategy="hold"), runs=10, steps=5, engine="importance")
    with pytest.raises(InputError, match=r"i\.i\.d\. dropouts"):
        sdnloop.simulate(sdnloop.Loop.from_scenario(ROOT / "examples" / "bursty.toml"), runs=10, steps=5,
                         engine="importance")


def test_a_sweep_of_a_grid_is_the_commands_grid():
    # the README's comparison of zero and hold on vector-mixed, each point with its own gain
    loop = sdnloop.Loop.from_scenario(ROOT / "examples" / "vector-mixed.toml")
    grid = sdnloop.sweep(loop, {"strategy": "zero,hold", "rbar": [5, 6]}, runs=20, steps=100, seed=1)
    assert grid.param == "strategy" and grid.params == ("strategy", "rbar")
    table = grid.to_pandas()
    assert list(zip(table["param_strategy"], table["param_rbar"], strict=True)) == [
        ("zero", 5.0), ("zero", 6.0), ("hold", 5.0), ("hold", 6.0)]
    np.testing.assert_allclose(table["J_exact"], [95.993, 84.02, 107.23, 82.216], rtol=5e-5)
    ax = sdnloop.sweep(loop, {"rbar": "5:6:2", "strategy": ["zero", "hold"]}, runs=20, steps=100).plot()
    assert sorted(line.get_label() for line in ax.get_lines()) == [
        "J_exact strategy=hold", "J_exact strategy=zero", "J_mc (Monte Carlo) strategy=hold",
        "J_mc (Monte Carlo) strategy=zero"]
    with pytest.raises(InputError, match="values: with a mapping"):
        sdnloop.sweep(loop, {"d": [2]}, [3])
    with pytest.raises(InputError, match="values: expected at least one value of d"):
        sdnloop.sweep(loop, {"d": []})


# The theory: each command prints its call's result


def cli_json(capsys, *argv: str) -> dict:
    import json

    from sdnloop.app.cli import main

    capsys.readouterr()
    assert main([*argv, "--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_pmax_and_robust_are_the_commands(capsys):
    scalar = ([[0.25]], [[1.0]])
    limit = sdnloop.pmax(scalar, h=1.0, d=2)
    assert isinstance(limit, sdnloop.PmaxResult) and limit.method == "closed-form"
    assert limit.p_max == pytest.approx(0.3619, abs=5e-5)  # Section IV's p_max
    assert limit.p_max == paper_loop().design().p_max
    assert cli_json(capsys, "pmax", "--A", "0.25", "--B", "1", "--h", "1", "--d", "2")["p_max"] == limit.p_max
    vector = sdnloop.pmax(control.ss([[0.3, 1], [0, -0.5]], [[0], [1]], np.eye(2), 0), h=0.5, d=2,
                          method="bisection")
    assert vector.lower <= vector.p_max <= vector.upper and vector.accuracy < 1e-5
    cert = sdnloop.robust(scalar, -0.7231, 0.3, h=1.0, d=2, sos=False)
    assert isinstance(cert, sdnloop.RobustResult) and cert.certified and 0.3 < cert.p_fail < limit.p_max
    cli = cli_json(capsys, "robust", "--A", "0.25", "--B", "1", "--h", "1", "--d", "2", "--K", "-0.7231",
                   "--p-hat", "0.3", "--no-sos")
    assert cli["certified"] and cli["p_fail"] == cert.p_fail
    assert not sdnloop.robust(scalar, -0.7231, 0.4, h=1.0, d=2, sos=False).certified
    with pytest.raises(InputError, match="method: closed-form needs a scalar plant"):
        sdnloop.pmax(([[0.3, 1], [0, -0.5]], [[0], [1]]), h=0.5, d=2, method="closed-form")
    with pytest.raises(InputError, match="p_hat"):
        sdnloop.robust(scalar, -0.7, 1.5, h=1.0, d=2)
    with pytest.raises(InputError, match="d: expected a whole number"):
        sdnloop.pmax(scalar, h=1.0, d=0)


def test_hset_and_bounds_are_the_commands(capsys):
    # the scalar plant under two exponential flows: the scan of hset and Theorem 2's exact set agree
    found = sdnloop.hset(([[0.25]], [[1.0]]), [sdnloop.Exp(0.2), "exp:rate=0.2"], d_max=6, grid=16)
    assert isinstance(found, sdnloop.HSet) and [iv.d for iv in found.intervals] == [[2, 3, 4, 5, 6]]
    cli = cli_json(capsys, "hset", "--A", "0.25", "--B", "1", "--rates", "0.2,0.2", "--d-max", "6",
                   "--grid", "16")
    assert cli["h_star"] == found.h_star and cli["intervals"] == [[iv.lo, iv.hi] for iv in found.intervals]
    edges = sdnloop.bounds(0.25, 0.4, h=0.5)
    assert isinstance(edges, sdnloop.Bounds) and edges.case == "bounded" and edges.best_d == 6
    assert edges.h_star == pytest.approx(found.h_star, abs=1e-9)
    assert edges.stabilizable_h == [(0.0, edges.h_star)]
    cli = cli_json(capsys, "bounds", "--A", "0.25", "--rbar", "0.4", "--h", "0.5")
    assert cli == same_json(edges.summary)
    assert str(edges).startswith("scalar plant A = 0.25, total rate rbar = 0.4: case 'bounded'")
    with pytest.raises(InputError, match="A: expected a scalar"):
        sdnloop.bounds([[1, 0], [0, 1]], 0.4)
    with pytest.raises(InputError, match=r"flows\.1: expected a delay law"):
        sdnloop.hset(([[0.8]], [[1]]), [0.5])


def test_simulate_and_check_give_what_their_commands_print(virtual_log, capsys):
    sim = sdnloop.simulate(sdnloop.Loop.from_scenario(PAPER), runs=200, steps=20, seed=5)
    cli = cli_json(capsys, "simulate", "--scenario", str(PAPER), "--runs", "200", "--steps", "20",
                   "--seed", "5")
    assert cli["ms"] == sim.summary["ms"] and cli["cost"] == same_json(sim.summary["cost"])
    assert sim.summary["backend"] == cli["backend"] == {"backend": "serial", "workers": 1}
    with pytest.raises(InputError, match="--workers: expected a whole number >= 1"):
        sdnloop.simulate(sdnloop.Loop.from_scenario(PAPER), runs=20, workers=0)
    with pytest.raises(InputError, match="--batch-runs: expected a whole number >= 1"):
        sdnloop.simulate(sdnloop.Loop.from_scenario(PAPER), runs=20, batch_runs=0)
    with pytest.raises(InputError, match="workers/scheduler: the cores engine runs here"):
        sdnloop.simulate(sdnloop.Loop.from_scenario(PAPER), runs=2, engine="cores", workers=2)
    verdict = sdnloop.check_log(virtual_log)
    checked = cli_json(capsys, "check", str(virtual_log))
    assert checked["ok"] is verdict.ok is True and checked["checks"] == same_json(verdict.as_dict()["checks"])


def test_the_papers_numbers_from_python_are_the_commands(capsys):
    checked = sdnloop.paper(only="example")
    assert isinstance(checked, sdnloop.PaperCheck) and checked.compared == len(
        [i for i in checked.items if i["agrees"] is not None])
    table = checked.to_pandas()
    assert table.loc["example:p", "agrees"] and table.loc["example:p", "paper"] == 0.1353
    assert set(checked.disagree) <= set(table.index) and "example:p" not in checked.disagree
    assert cli_json(capsys, "paper", "--only", "example") == same_json(checked.summary)
    with pytest.raises(InputError, match="only: expected"):
        sdnloop.paper(only="figures")


@pytest.mark.parametrize("call", [
    lambda missing, out: sdnloop.read_log(missing),
    lambda missing, out: sdnloop.check_log(missing),
    lambda missing, out: sdnloop.info(missing),
    lambda missing, out: sdnloop.plot_log(missing, out),
    lambda missing, out: sdnloop.recover(missing, out),
    lambda missing, out: sdnloop.convert(missing, out),
    lambda missing, out: sdnloop.convert(missing, out, to="ros2"),
    lambda missing, out: sdnloop.resim(missing, out),
], ids=["read_log", "check_log", "info", "plot_log", "recover", "convert", "convert-ros2", "resim"])
def test_a_missing_log_is_a_log_error_never_an_exit(tmp_path, call):
    with pytest.raises(LogError, match=r"missing\.mcap"):
        call(tmp_path / "missing.mcap", tmp_path / "out")
    assert sorted(tmp_path.iterdir()) == []  # and nothing written


def test_rotate_and_retire_are_the_keys_commands(tmp_path, capsys):
    import json

    ids = sdnloop.new_keys(tmp_path / "py")
    new_id = sdnloop.rotate_key(tmp_path / "py", "controller")
    assert new_id == max(ids.values()) + 1
    ring = json.loads((tmp_path / "py" / "keyring.json").read_text())["keys"]
    assert {e["id"] for e in ring if e["role"] == "controller"} == {ids["controller"], new_id}
    assert sdnloop.retire_key(tmp_path / "py", ids["controller"]) == "controller"
    ring = json.loads((tmp_path / "py" / "keyring.json").read_text())["keys"]
    assert [e["id"] for e in ring if e["role"] == "controller"] == [new_id]
    # the commands make the same calls: the same ids, the same refusals
    cli_dir = str(tmp_path / "cli")
    assert cli_json(capsys, "keys", "new", cli_dir)["keys"] == ids
    assert cli_json(capsys, "keys", "rotate", cli_dir, "controller") == {
        "dir": cli_dir, "role": "controller", "id": new_id}
    assert cli_json(capsys, "keys", "retire", cli_dir, str(ids["controller"])) == {
        "dir": cli_dir, "role": "controller", "retired": ids["controller"]}
    with pytest.raises(InputError, match="rotate first"):
        sdnloop.retire_key(tmp_path / "py", new_id)
    with pytest.raises(InputError, match="role: expected one of"):
        sdnloop.rotate_key(tmp_path / "py", "plnat")
    with pytest.raises(InputError, match=r"key_id: expected a key id 1\.\.255"):
        sdnloop.retire_key(tmp_path / "py", 0)
    from sdnloop.app.cli import main

    assert main(["keys", "rotate", cli_dir, "plnat"]) == 2  # the command names its argument
    assert "ROLE: expected one of" in capsys.readouterr().err


def test_a_sweep_with_out_writes_the_commands_files_and_resumes(tmp_path, capsys):
    import csv

    loop = sdnloop.Loop.from_scenario(PAPER)
    swept = sdnloop.sweep(loop, "d", [2, 3], runs=20, steps=20, seed=1, batch_runs=10, out=tmp_path / "py")
    assert swept.csv == tmp_path / "py" / "sweep.csv" and swept.csv.is_file()
    assert set(swept.figures) == {"mean_square", "cost"} and all(p.is_file() for p in swept.figures.values())
    assert swept.summary["points"] == 2 and swept.summary["resumed"] == 0 and swept.summary["failed"] == 0
    payload = cli_json(capsys, "sweep", "--scenario", str(PAPER), "--param", "d=2,3", "--runs", "20",
                       "--steps", "20", "--seed", "1", "--batch-runs", "10", "--out", str(tmp_path / "cli"))

    def table(path) -> list[dict]:  # the rows, without the columns naming the scenario's source
        with open(path, newline="", encoding="utf-8") as f:
            return [{k: v for k, v in r.items() if not k.startswith("scenario")} for r in csv.DictReader(f)]

    assert table(swept.csv) == table(payload["csv"])
    assert [same_json(r) for r in swept.rows] == payload["rows"]
    again = sdnloop.sweep(loop, "d", [2, 3], runs=20, steps=20, seed=1, batch_runs=10, out=tmp_path / "py",
                          resume=True)
    assert again.summary["resumed"] == 2 and again.rows == swept.rows
    with pytest.raises(InputError, match="other settings"):
        sdnloop.sweep(loop, "d", [2, 3], runs=30, steps=20, seed=1, batch_runs=10, out=tmp_path / "py",
                      resume=True)
    with pytest.raises(InputError, match="--workers: expected a whole number >= 1"):
        sdnloop.sweep(loop, "d", [2], workers=0)
    with pytest.raises(InputError, match="--scheduler: expected tcp://HOST:PORT"):
        sdnloop.sweep(loop, "d", [2], scheduler="localhost")
    with pytest.raises(InputError, match="--out: a live sweep writes its points' logs in a directory"):
        sdnloop.sweep(loop, "d", [2], live=True)
    with pytest.raises(InputError, match=r"--out .*sweep\.csv: is a file"):
        sdnloop.sweep(loop, "d", [2], out=swept.csv)
    with pytest.raises(InputError, match="time_scale: expected"):
        sdnloop.sweep(loop, "d", [2], live=True, time_scale=0, out=tmp_path / "live")
    assert not (tmp_path / "live").exists()


def test_replay_and_start_service_refuse_bad_input_before_anything_starts(virtual_log, tmp_path):
    with pytest.raises(InputError, match="--rate: expected a number > 0"):
        sdnloop.replay(virtual_log, speed=0)
    with pytest.raises(InputError, match="speed: expected a number"):
        sdnloop.replay(virtual_log, speed="fast")  # type: ignore[arg-type]
    with pytest.raises(InputError, match=r"--start-offset: expected model seconds in \[0, 43\]"):
        sdnloop.replay(virtual_log, start_offset=1e6)
    with pytest.raises(InputError, match="--passes: expected a whole number >= 1"):
        sdnloop.replay(virtual_log, passes=0)
    with pytest.raises(LogError, match=r"missing\.mcap"):
        sdnloop.replay(tmp_path / "missing.mcap")
    with pytest.raises(LogError, match="-v"):  # a name like a flag is a file's, never an exit
        sdnloop.replay("-v")
    with pytest.raises(InputError, match="name: expected one of record"):
        sdnloop.start_service("plnat", paper_loop())
    with pytest.raises(InputError, match="scenario: a router takes none"):
        sdnloop.start_service("router", paper_loop())
    with pytest.raises(InputError, match="scenario: expected the loop"):
        sdnloop.start_service("plant")
    with pytest.raises(InputError, match="scenario: the links take a shared scenario file"):
        sdnloop.start_service("links", paper_loop())
    with pytest.raises(InputError, match=r"flows: expected flow numbers like \[1, 3\]"):
        sdnloop.start_service("pathsim", paper_loop(), flows="one")
