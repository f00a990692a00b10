"""``sdnloop plot``: three readable PNGs from a real simulated log."""

from __future__ import annotations

import json

import numpy as np
from helpers import paper_scenario
from helpers import sdnloop as _cli

from sdnloop.offline.simulate import simulate_log

# the paper's plant (examples/paper-stable.toml) behind a lossy and a constant flow
RAW = paper_scenario(flows=[{"delay": "exp:rate=0.5,loss=0.05"}, {"delay": "const:value=1.5"}])


def test_plot_writes_three_nonblank_pngs(tmp_path):
    import matplotlib.image as mpimg

    log = tmp_path / "run.mcap"
    simulate_log(log, RAW, 150, 4)
    out = _cli("plot", str(log), "--out", str(tmp_path / "figs"), "--json")
    assert out.returncode == 0, out.stderr
    files = json.loads(out.stdout)
    assert set(files) == {"state", "delays", "dropouts"}
    for path in files.values():
        img = mpimg.imread(path)
        assert img.shape[0] > 300 and img.shape[1] > 600
        assert float(np.std(img[..., :3])) > 0.05  # not a blank canvas


def test_plot_default_directory_and_bad_log(tmp_path):
    log = tmp_path / "run.mcap"
    simulate_log(log, {**RAW, "flows": [{"delay": "exp:rate=1.0"}]}, 40, 1)
    ok = _cli("plot", str(log))
    assert ok.returncode == 0, ok.stderr
    assert (tmp_path / "run-plots" / "state.png").exists()
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    bad = _cli("plot", str(junk))
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
