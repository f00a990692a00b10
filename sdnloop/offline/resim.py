"""``sdnloop resim LOG --out NEW``: the logged loop again, on its own delay draws, with another d or K.

"What if" for the paper's event-driven strategy (Section III-A): every copy ``i`` of every command
``k`` keeps the delay ``d_k^i`` it had in the log (``/flow/<i>/shaped``; lost copies stay lost; a
duplicate keeps its own; a rate-limited link's time is in the recorded delay already), and
the loop ``x_{k+1} = A_h x_k + gamma_{k-d} B_h u_{k-d}`` is re-run in virtual time with another
application time ``d`` (so ``gamma_k = 1[min_i d_k^i <= d h]`` changes) or another gain ``K``
(Lemma 1's policy otherwise, redesigned for the new ``p``). Process noise, when the run had any, is
replayed too: ``w_k = x_{k+1} - A_h x_k - B_h v_k`` from the log. The new log is a complete run
log; ``check`` judges it against the scenario with the new ``d`` (the draws still follow ``F_i``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sdnloop.errors import InputError, LogError
from sdnloop.log.contract import TOPIC_APPLY
from sdnloop.result import Result


def configure_resim(parser) -> None:
    parser.add_argument("log", metavar="LOG.mcap", help="the run log whose delay draws to reuse")
    parser.add_argument("--d", type=int, default=None, help="new application time, in periods")
    parser.add_argument("--K", default=None, metavar="GAIN", help="new gain on the predicted state")
    parser.add_argument("--design-p", type=float, default=None, metavar="P",
                        help="design the gain for this dropout rate instead of the new p")
    parser.add_argument("--out", required=True, metavar="NEW.mcap", help="where to write the new run log")


def recorded_delays(run, m: int) -> tuple[np.ndarray, int]:
    """``(delays, steps)``: delays[k, i] of copy i+1 of command k (inf = lost), k < steps."""
    per_flow = _per_flow(run, m, duplicates=False)
    steps = min(len(g) for g in per_flow)
    for i, got in enumerate(per_flow, start=1):
        missing = sorted(set(range(steps)) - set(got))
        if missing:
            raise LogError(f"{run.path}: /flow/{i}/shaped has no record for k={missing[0]}; "
                           "resim needs every copy's delay")
    return np.array([[per_flow[i][k] for i in range(m)] for k in range(steps)]), steps


def recorded_duplicates(run, m: int, steps: int) -> list[np.ndarray | None]:
    """Per flow, the delay of each ``k``'s duplicate (inf: none), or None for a flow without any."""
    out: list[np.ndarray | None] = []
    for got in _per_flow(run, m, duplicates=True):
        out.append(np.array([got.get(k, np.inf) for k in range(steps)]) if got else None)
    return out


def _per_flow(run, m: int, duplicates: bool) -> list[dict[int, float]]:
    """Per flow, ``k -> delay`` of its copies' records (or of their duplicates')."""
    flows = run.flows()
    if sorted(flows) != list(range(1, m + 1)):
        raise LogError(f"{run.path}: expected /flow/1..{m}/shaped records, found flows {sorted(flows)}")
    return [{r.k: (np.inf if r.delay is None else r.delay) for r in flows[i].records
             if bool(getattr(r, "duplicate", False)) == duplicates} for i in range(1, m + 1)]


def recorded_noise(run, setup) -> np.ndarray:
    """``w_k = x_{k+1} - A_h x_k - B_h v_k`` from the log, ``v_k`` the input the plant integrated.

    ``v_k`` comes from ``/actuator/apply`` of ``k - d``, or zero where the live plant got that
    decision too late (an ``apply_missing`` event), as :func:`sdnloop.offline.check.applied_inputs`.
    """
    from sdnloop.offline.check import applied_inputs, arrange

    view = arrange(run)
    inputs = applied_inputs(view, setup.d, setup.B_h.shape[1])
    out = []
    for k in range(max(view.states)):
        if k not in view.states or k + 1 not in view.states:
            raise LogError(f"{run.path}: /plant/state k={k if k not in view.states else k + 1} is missing; "
                           "cannot recover the process noise")
        x, x_next = np.asarray(view.states[k]["x"]), np.asarray(view.states[k + 1]["x"])
        out.append(x_next - setup.A_h @ x - setup.B_h @ inputs[k])
    return np.array(out)


def run_resim(args) -> Result:
    from controller.design.loop_design import design_loop
    from pathsim.draws import ReplayedDelays
    from sdnloop.log.reader import read_run
    from sdnloop.offline.simulate import write_virtual_log
    from sdnloop.offline.virtual_loop import ReplayedNoise

    if Path(args.out).resolve() == Path(args.log).resolve():
        raise InputError("--out: must differ from the input log")
    run = read_run(args.log)
    scenario = run.scenario()
    original = design_loop(scenario)
    delays, steps = recorded_delays(run, scenario.m)
    noise_rng = None
    if original.noise_std > 0:
        noise = recorded_noise(run, original)
        steps = min(steps, len(noise))
        noise_rng = ReplayedNoise(noise)
    if steps < 1:
        raise LogError(f"{run.path}: no complete step to re-run")
    setup = design_loop(scenario, d=args.d, K=args.K, design_p=args.design_p)
    setup.require_gain()
    dups = recorded_duplicates(run, scenario.m, steps)
    dists = [ReplayedDelays(delays[:, i], dups[i]) for i in range(scenario.m)]
    seed = run.meta.seed if run.meta is not None else 0
    new = write_virtual_log(args.out, setup, steps, seed, dists=dists, noise_rng=noise_rng,
                            options={"engine": "resim", "source_log": Path(args.log).name})
    old_applied = np.array([r.applied for r in run.records(TOPIC_APPLY)], dtype=bool)
    sq_new = np.einsum("ij,ij->i", new.x, new.x)
    payload = {
        "log": str(args.out), "source": str(args.log), "steps": steps, "d": setup.d,
        "K": np.atleast_2d(setup.require_gain()).tolist(), "gain_source": setup.gain_source,
        "p": setup.p, "p_max": setup.p_max, "stabilizable": setup.stabilizable,
        "dropout_rate": new.dropout_rate,
        "original": {"d": original.d,
                     "dropout_rate": float(1 - old_applied.mean()) if old_applied.size else None},
        "final_x_sq": float(sq_new[-1]) if np.isfinite(sq_new[-1]) else None,
    }
    orig_rate = payload["original"]["dropout_rate"]
    text = "\n".join([
        f"re-simulated {steps} steps of {args.log} on its recorded delays -> {args.out}",
        f"d: {original.d} -> {setup.d};  K = {payload['K']} ({setup.gain_source})",
        f"dropout rate: {'n/a' if orig_rate is None else f'{orig_rate:.4f}'} -> "
        f"{'n/a' if new.dropout_rate is None else f'{new.dropout_rate:.4f}'} (theory p = {setup.p:.4f}, "
        f"p_max = {setup.p_max:.4f})",
        f"|x_N|^2 = {payload['final_x_sq']}",
    ])
    return Result(payload=payload, text=text)
