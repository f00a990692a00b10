# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A tour of sdnloop from Python
#
# The paper's example (Section IV): the scalar plant `dx/dt = 0.25 x + u`, sampled every `h = 1`,
# commands applied `d = 2` periods after they are sent, each sent over `m = 2` flows with
# exponential delays of rate 0.5. This notebook designs its controller, simulates it, sweeps the
# application time, runs it live, checks the log and re-runs it with another `d`, as the command
# line does.
#
# It is kept as plain text (jupytext's percent format): open it in Jupyter with jupytext, or run
# it as a script, `python docs/tour.py`. The test suite executes it as a notebook, and `make docs`
# renders it with its outputs as `docs/tour.md`.

# %%
import os
import tempfile
from pathlib import Path

import control
import numpy as np

import sdnloop

# %% [markdown]
# ## The loop
#
# From a scenario file, the same one the command line reads:

# %%
examples = next(p for p in (Path("examples"), Path("../examples")) if p.is_dir())
loop = sdnloop.Loop.from_scenario(examples / "paper-stable.toml")
loop

# %% [markdown]
# Or built in Python, the plant a python-control system (continuous here; a discrete one brings
# its own `dt` as the sampling period):

# %%
plant = control.ss([[0.25]], [[1.0]], [[1.0]], [[0.0]])
loop = sdnloop.Loop(plant=plant, h=1.0, d=2, flows=[sdnloop.Exp(0.5)] * 2, x0=[2.0])

# %% [markdown]
# ## The design
#
# `p` is the dropout rate the two flows produce at the deadline `d h`, `p = e^{-2}`; the loop is
# stabilizable since `p < p_max`. `K` acts on the predicted state, `u_k = K xhat_{k+d|k-1}`.

# %%
design = loop.design(moments=10)
print(f"p = {design.p:.4f}, p_max = {design.p_max:.4f}, K = {design.K}, J = {design.J:.4g}")
print("E|x_k|^2, k = 0..10:", np.round(design.moments, 3))

# %% [markdown]
# The closed loop comes back as python-control systems on `z_k = [x_k, u_{k-2}, u_{k-1}]`: the
# mode where every command arrives in time, and the mode where the one due now is lost.

# %%
on_time, lost = design.closed_loop(), design.closed_loop(dropout=True)
print("poles, every command on time:", np.round(on_time.poles(), 4))
print("poles, the command due now lost:", np.round(lost.poles(), 4))

# %% [markdown]
# Theorem 2: with slower flows (rate 0.2 each, `rbar = 0.4`) the sampling period has an upper
# bound `h_u` (the paper's 0.8571; the exact set ends just below it), and `h = 1` cannot be
# stabilized with any `d`:

# %%
edges = sdnloop.bounds(0.25, rbar=0.4, h=1.0)
print(f"h_u = {edges.h_u:.4f}, exact h_star = {edges.h_star:.4f}; at h = 1 the best d: {edges.best_d}")

# %% [markdown]
# ## A Monte Carlo
#
# `E|x_k|^2` over 500 runs against its exact value (the paper's Fig. 3):

# %%
sim = sdnloop.simulate(loop, runs=500, steps=30, seed=1)
print(f"dropout rate {sim.dropout_rate:.3f}; J measured {sim.J:.4g}, exact {sim.J_exact:.4g}")
sim.to_pandas().head()

# %%
ax = sim.plot()

# %% [markdown]
# Past `k` of about 20 the plain runs' band cannot be trusted (the README's "The band of
# E|x_k|^2"); importance sampling of the dropouts reaches late `k` and rare tails, `P(|x_k| > 2)`
# here, each estimate with its own verdict:

# %%
rare = sdnloop.simulate(loop, runs=2000, steps=60, seed=1, engine="importance", tails=[2.0])
print(f"trusted at {sum(rare.summary['band_trusted'])} of {len(rare.ms)} steps")
rare.to_pandas().iloc[[20, 40, 60]]

# %% [markdown]
# ## A sweep of the application time
#
# Each `d` with its own gain: theory, the exact cost and the measured one. The progress line
# (`progress=True`) is redrawn in place, in a notebook as on a terminal.

# %%
sweep = sdnloop.sweep(loop, "d", [2, 3, 4], runs=100, steps=40, seed=1, progress=True)
sweep.to_pandas()[["param_d", "p", "p_max", "theory", "J_exact", "J_mc"]]

# %%
ax = sweep.plot()

# %% [markdown]
# ## A live run, its log in pandas, and its check
#
# `run_live` runs the loop as `sdnloop demo` does: the plant, the controller, the two flows'
# shapers, the actuator and the recorder, each its own process, over Zenoh on loopback in real
# time (60 periods of 10 ms here). Its log's topics come out as pandas tables, and `check_log`
# proves from it that the loop kept the paper's rules. The logs of the rest of the tour go to a
# scratch folder.

# %%
os.chdir(tempfile.mkdtemp(prefix="sdnloop-tour-"))
log = sdnloop.run_live(loop, steps=60, seed=1, out="tour-live.mcap")
log.to_pandas("/actuator/apply").head()

# %%
verdict = sdnloop.check_log(log)
for check in verdict.checks:
    print(f"{check.name:18} {'pass' if check.ok else 'FAIL'}  {check.detail}")

# %% [markdown]
# ## The log's tools
#
# What `sdnloop info`, `resim` and `convert` do from the shell, each a call with a typed result
# (`print` gives the command's text). What the log holds:

# %%
print(sdnloop.info(log))

# %% [markdown]
# "What if": the run again in virtual time, each copy arriving when the log says it did, with
# `d = 3` instead, and its check; and a window of the run, model seconds 10 to 20, as its own log.

# %%
whatif = sdnloop.resim(log, "whatif.mcap", d=3)
print(whatif)
print("check:", "pass" if sdnloop.check_log(whatif.path).ok else "FAIL")

# %%
window = sdnloop.convert(log, "window.mcap", start=10, end=20)
sdnloop.read_log(window.out).to_pandas("/plant/state")[["k", "t", "x"]].head(3)

# %% [markdown]
# `sdnloop replay` from here: the log's records go out again on their Zenoh keys, spaced as logged
# (and to Foxglove too, with `port=`), in a thread of this kernel; the handle pauses, steps, seeks
# and changes the speed as the replay's keys do in a terminal. From the run's `t0` (the log begins
# before it, while the services start), paused at first: one record, then from model second 30 at
# 20 times the logged pace:

# %%
with sdnloop.replay(log, start_offset=0, paused=True, start_delay=0) as replay:
    print(replay.step())
    replay.seek(30)
    replay.speed = 20
    replay.play()
    played = replay.wait(60)
print(f"{played['sent']} records sent, the window [{played['window_model_s'][0]:g}, "
      f"{played['window_model_s'][1]:g}] model s")

# %% [markdown]
# The same loop under a virtual clock: the loop's own cores, run by the simulator, write the same
# log contract, with no wall time at all (the timing check has nothing to measure, so it passes).

# %%
sdnloop.simulate(loop, runs=1, steps=60, seed=1, engine="cores", out="tour-virtual.mcap")
assert sdnloop.check_log("tour-virtual.mcap").ok
