"""The Monte Carlo's batches: a seed's result does not depend on the order the batches finish in
(what a cluster changes), and the bootstrap band with its per-k verdict."""

from __future__ import annotations

import numpy as np
from helpers import PAPER_TOML

from controller.design.cost import square_norm_spread
from controller.design.loop_design import design_loop
from sdnloop.offline.backend import SerialBackend
from sdnloop.offline.montecarlo import batch_sizes, batch_tasks, combine, run_batch
from sdnloop.offline.ms_band import square_band
from sdnloop.offline.simulate import loop_spec, simulate_vectorized
from sdnloop.scenario import load_scenario


def test_batch_cut_depends_on_runs_and_batch_size_only():
    assert batch_sizes(10, 4) == [4, 4, 2]
    assert batch_sizes(8, 4) == [4, 4]
    assert batch_sizes(3, 4) == [3]


def test_batches_run_in_any_order_give_the_same_bits():
    setup = design_loop(load_scenario(PAPER_TOML))
    spec = loop_spec(setup, setup.require_gain(), 20)
    tasks = batch_tasks(spec, 2500, 9, batch_runs=600, keep_runs=True)
    forward = combine([run_batch(t) for t in tasks], 0.99)
    backward = {t.batch: run_batch(t) for t in reversed(tasks)}
    shuffled = combine([backward[j] for j in range(len(tasks))], 0.99)
    np.testing.assert_array_equal(forward.ms, shuffled.ms)
    np.testing.assert_array_equal(forward.sq, shuffled.sq)
    assert forward.dropouts == shuffled.dropouts
    via_backend = simulate_vectorized(spec, 2500, 9, 0.99, SerialBackend(), 600)
    np.testing.assert_array_equal(via_backend.ms, forward.ms)
    other_seed = simulate_vectorized(spec, 2500, 10, 0.99, SerialBackend(), 600)
    assert not np.array_equal(other_seed.ms, forward.ms)


def test_band_is_a_point_before_the_first_decision_and_says_why_it_is_not_trusted():
    setup = design_loop(load_scenario(PAPER_TOML))
    K = setup.require_gain()
    steps = 60
    res = simulate_vectorized(loop_spec(setup, K, steps), 2000, 1, 0.99, SerialBackend(), 4000)
    sd = square_norm_spread(setup.A_h, setup.B_h, K, setup.p, setup.d, setup.x0, steps, p_model=setup.p_model)
    band = square_band(res.sq, 0.99, 1, sd)
    assert band.lo[0] == band.hi[0] == 4.0 and band.trusted[0]
    assert np.all(band.lo <= res.ms + 1e-12) and np.all(res.ms <= band.hi + 1e-12)
    # 2000 runs do not show the tail that carries E|x_60|^2: not trusted, and the reason says so
    assert not band.trusted[steps] and "missed the rare runs" in band.why[steps]
    no_exact = square_band(res.sq, 0.99, 1, None)
    assert not any(no_exact.trusted) and "not known" in no_exact.why[5]


def test_commands_that_run_serially_do_not_import_dask():
    """distributed is imported only when a cluster is asked for (it costs about a second)."""
    import subprocess
    import sys

    code = ("import sys; import sdnloop.offline.sweep, sdnloop.offline.simulate, sdnloop.offline.backend; "
            "print(any(m == 'dask' or m.startswith(('dask.', 'distributed')) for m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_bad_backend_options_are_one_line_and_exit_2(tmp_path, monkeypatch):
    from pathlib import Path

    from helpers import sdnloop

    monkeypatch.chdir(tmp_path)

    for args, field in ((("simulate", "--workers", "0"), "--workers"),
                        (("simulate", "--batch-runs", "0"), "--batch-runs"),
                        (("sweep", "--param", "d=1,2", "--scheduler", "host:1"), "--scheduler")):
        out = sdnloop(*args[:1], "--scenario", str(PAPER_TOML), *args[1:], timeout=60)
        assert out.returncode == 2 and field in out.stderr and "Traceback" not in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1
    assert not (Path.cwd() / "sweep-out").exists()  # nothing written for a bad option


def test_a_saved_points_file_cut_before_its_first_line_holds_nothing_and_inf_survives(tmp_path):
    from sdnloop.offline.sweep import _saved_line, _saved_rows

    empty = tmp_path / "points.jsonl"
    empty.write_text("")
    assert _saved_rows(empty, {"seed": 1}) == {}
    kept = tmp_path / "kept.jsonl"
    row = {"J_mc_hi": np.float64(np.inf), "_curves": 1}  # an infinite bound, and what is not saved
    kept.write_text('{"settings": {"seed": 1}}\n' + _saved_line(3, row))
    assert _saved_rows(kept, {"seed": 1}) == {3: {"J_mc_hi": float("inf")}}
