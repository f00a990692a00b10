"""The tour notebook (``docs/tour.py``, jupytext's percent format), executed as a notebook: turned
into one by jupytext and run cell by cell by nbclient on a real ``ipykernel``, as ``make docs`` runs
it (``docs/render_tour.py``). It says what the paper's example says (its live run: real service
processes over Zenoh), a progress line reaches the notebook redrawn in place, and ``docs/tour.md``
is the rendering of the current source.

The notebook is executed once for the module: its tests share one worker (``xdist_group``)."""

from __future__ import annotations

import importlib.util

import pytest
from helpers import ROOT

TOUR = ROOT / "docs" / "tour.py"
_spec = importlib.util.spec_from_file_location("render_tour", ROOT / "docs" / "render_tour.py")
assert _spec is not None and _spec.loader is not None
render_tour = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(render_tour)

pytestmark = pytest.mark.xdist_group("tour")

#: The check whose verdict the host's load can move (a copy made late by a stalled service), not a rule.
LOAD_MOVES = {"timing"}


@pytest.fixture(scope="module")
def tour(tmp_path_factory):
    """The tour executed. The kernel (and the demo it starts) makes its scratch folders in a folder
    of the test's, which it inherits as ``TMPDIR``."""
    scratch = tmp_path_factory.mktemp("tour-tmp")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("TMPDIR", str(scratch))
        nb = render_tour.execute()
    assert any(scratch.glob("sdnloop-tour-*/tour-live.mcap"))  # its logs went there, not elsewhere
    return nb


def code_cell(nb, text: str):
    """The one code cell whose source holds ``text``."""
    cells = [c for c in nb.cells if c.cell_type == "code" and text in c.source]
    assert len(cells) == 1, f"{len(cells)} code cells hold {text!r}"
    return cells[0]


def stream(cell, name: str) -> str:
    return "".join(o.text for o in cell.outputs if o.output_type == "stream" and o.name == name)


def test_the_tour_is_a_percent_format_notebook():
    text = TOUR.read_text(encoding="utf-8")
    assert "format_name: percent" in text
    cells = [line for line in text.splitlines() if line.startswith("# %%")]
    assert len(cells) >= 10 and sum("[markdown]" in c for c in cells) >= 5


def test_every_cell_runs_in_order_on_a_kernel(tour):
    code = [c for c in tour.cells if c.cell_type == "code"]
    assert [c.execution_count for c in code] == list(range(1, len(code) + 1))
    assert [o for c in code for o in c.outputs if o.output_type == "error"] == []
    assert tour.metadata.kernelspec.name == "python3" and len(code) >= 15


def test_the_tour_finds_the_papers_numbers(tour):
    nb = tour
    # p = e^{-2} and the p_max of Section IV, Lemma 1's gain and the exact cost
    design = stream(code_cell(nb, "loop.design("), "stdout")
    assert "p = 0.1353, p_max = 0.3619, K = [[-0.72311663]], J = 50.19" in design
    # Theorem 2's h_u of the paper's slower flows, and h = 1 beyond every d
    bounds = stream(code_cell(nb, "sdnloop.bounds("), "stdout")
    assert bounds == "h_u = 0.8571, exact h_star = 0.8560; at h = 1 the best d: None\n"
    # the sweep's table: the paper's d = 2 is the cheapest, every d stabilizable
    table = code_cell(nb, "sdnloop.sweep(").outputs[-1].data["text/plain"]
    assert table.count("stabilizable") == 3 and "50.189813" in table
    # the live run's check passes every rule (its timing is the host's load, not a rule)
    words = [line.split() for line in stream(code_cell(nb, "sdnloop.check_log(log)"), "stdout").splitlines()]
    verdicts = {w[0]: w[1] for w in words if w[1:2] in (["pass"], ["FAIL"])}
    assert set(verdicts) >= {"deadline_rule", "model_consistency", "delays", "dropout_rate", "completeness"}
    assert [name for name, result in verdicts.items() if result == "FAIL" and name not in LOAD_MOVES] == []
    # importance sampling trusts every k of the paper's example (the README's rare-events section)
    assert "trusted at 61 of 61 steps" in stream(code_cell(nb, 'engine="importance"'), "stdout")
    # the log's tools: what the live log holds, and its re-run with d = 3, which checks
    about = stream(code_cell(nb, "sdnloop.info(log)"), "stdout").splitlines()
    assert "complete  yes" in about
    assert any(line.startswith("scenario  n=1 q=1 h=1.0 d=2 m=2") for line in about)
    whatif = stream(code_cell(nb, "sdnloop.resim("), "stdout")
    assert "d: 2 -> 3;" in whatif and "theory p = 0.0498" in whatif and whatif.endswith("check: pass\n")
    window = code_cell(nb, "sdnloop.convert(").outputs[-1].data["text/plain"].splitlines()
    assert [line.split()[1] for line in window[1:]] == ["10", "11", "12"]
    # the replay driven from the notebook: paused at t0, one step, then from model second 30 to the end
    import ast

    first, last = stream(code_cell(nb, "sdnloop.replay("), "stdout").splitlines()
    stepped = ast.literal_eval(first)
    assert stepped["state"] == "paused" and stepped["sent"] == 1 and stepped["start_s"] == 0.0
    assert last.endswith(f"records sent, the window [0, {stepped['end_s']:g}] model s")
    assert int(last.split()[0]) > 1
    # the figures reach the notebook as images
    for text in ("ax = sim.plot()", "ax = sweep.plot()"):
        assert any("image/png" in o.get("data", {}) for o in code_cell(nb, text).outputs)


def test_the_sweeps_progress_line_is_redrawn_in_the_notebook(tour):
    nb = tour
    err = stream(code_cell(nb, "progress=True"), "stderr")
    # a notebook redraws on a carriage return alone; a terminal's erase-line is not sent to it
    assert err.startswith("\rsweep [") and "\x1b[" not in err
    draws = err.split("\r")[1:]
    assert [d.split()[2] for d in draws] == ["1/3", "2/3", "3/3"]
    assert all(not d.endswith("\n") for d in draws[:-1]) and draws[-1].endswith("\n")
    assert "[" + "#" * 30 + "]" in draws[-1] and "300/300 runs" in draws[-1]


def _source_of(markdown: str) -> list[str]:
    """The rendered tour less its outputs (the ``text`` blocks and the figures): what the source
    decides, where the outputs are the host's (the live run's times, a figure's bytes)."""
    kept, in_output = [], False
    for line in markdown.splitlines():
        if line == "```text":
            in_output = True
        elif in_output:
            in_output = line != "```"
        elif line.strip() and not line.startswith("![figure"):
            kept.append(line)
    return kept


def test_docs_tour_md_is_the_rendering_of_the_current_source(tour, tmp_path):
    nb = tour
    markdown, figures = render_tour.render(nb)
    render_tour.write(markdown, figures, tmp_path / "tour.md")
    assert (tmp_path / "tour.md").read_text(encoding="utf-8") == markdown
    assert sorted(p.name for p in (tmp_path / render_tour.FIGURES).iterdir()) == ["1.png", "2.png"]
    assert all(png.startswith(b"\x89PNG\r\n\x1a\n") for png in figures.values())
    # the progress line as a notebook shows it: its last redraw only
    assert "3/3 points" in markdown and "1/3 points" not in markdown
    committed = render_tour.RENDERED.read_text(encoding="utf-8")
    assert _source_of(committed) == _source_of(markdown), "docs/tour.md is stale: run make docs"
    for name in figures:
        assert (render_tour.RENDERED.parent / render_tour.FIGURES / name).is_file()
