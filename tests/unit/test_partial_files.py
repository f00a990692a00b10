"""A log or a sweep's saved points is written beside its target under a fresh random name, then
renamed over it: a symlink planted at ``OUT.partial`` (a name known in advance) is never followed.
"""

from __future__ import annotations

import os
import stat

from sdnloop.log.convert import convert
from sdnloop.log.reader import read_run
from sdnloop.log.recover import recover
from sdnloop.log.writer import temp_beside
from sdnloop.offline.simulate import simulate_log
from sdnloop.scenario import scenario_from_dict

PAPER = {"A": 0.25, "B": 1.0, "h": 1.0, "d": 2, "x0": [2.0],
         "flows": [{"delay": "exp:rate=0.5"}, {"delay": "exp:rate=0.5"}]}


def _plant(tmp_path, victim, out_name):
    """Symlinks to ``victim`` where a writer of ``out_name`` with a fixed temporary name would write."""
    for suffix in (".partial", ".tmp"):
        (tmp_path / f"{out_name}{suffix}").symlink_to(victim)


def test_a_fresh_file_is_new_random_and_plain(tmp_path):
    final = tmp_path / "out.mcap"
    a, b = temp_beside(final), temp_beside(final)
    assert a != b and a.parent == b.parent == tmp_path
    for p in (a, b):
        st = os.lstat(p)
        assert stat.S_ISREG(st.st_mode) and st.st_size == 0
        umask = os.umask(0)
        os.umask(umask)
        assert stat.S_IMODE(st.st_mode) == 0o666 & ~umask


def test_simulate_recover_and_convert_never_write_through_a_planted_symlink(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_bytes(b"precious")
    for name in ("sim.mcap", "fixed.mcap", "cut.mcap"):
        _plant(tmp_path, victim, name)
    simulate_log(tmp_path / "sim.mcap", scenario_from_dict(PAPER), steps=10, seed=1)
    recover(tmp_path / "sim.mcap", tmp_path / "fixed.mcap")
    convert([tmp_path / "fixed.mcap"], tmp_path / "cut.mcap", start="2")
    assert victim.read_bytes() == b"precious"
    for name in ("sim.mcap", "fixed.mcap", "cut.mcap"):
        assert not (tmp_path / name).is_symlink() and read_run(tmp_path / name).complete, name
    # nothing left behind but the planted links
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith((".partial", ".tmp"))
                  and not p.is_symlink()) == []
