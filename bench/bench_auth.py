"""Authentication's own share of a copy's CPU: the cores' hot path with the run's link tags and without.

One command's way through the loop, in one process and with no I/O, through the live loop's own
cores: the plant publishes ``x_k`` (:class:`sdnloop.plant_core.PlantCore`), the controller answers
with ``m`` copies (:class:`controller.core.ControllerCore`), the shaper checks and admits each
(:class:`pathsim.shaper_core.ShaperCore`, a zero delay so each is released at once), the actuator
takes each and decides ``k`` (:class:`actuator.deadline.Actuator`), and the plant integrates the
apply. Run once with the link keys of an in-memory key agreement (every tag made and checked as in
a live run) and once without (authentication off), in paired rounds in one sitting; the difference
per copy is what authentication costs the loop's processes together, apart from any transport,
spin or log. The target: at most 10 us per copy.

    python -m bench.bench_auth [--steps N] [--m M] [--rounds R]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from actuator.deadline import Actuator
from controller.core import ControllerCore, PublishCopy
from controller.policy import PredictorPolicy
from pathsim.shaper import Shaper
from pathsim.shaper_core import Release, ShaperCore
from sdnloop.plant import Plant
from sdnloop.plant_core import PlantCore, PublishSample
from sdnloop.wire import Identity, Keyring, LinkMacs, RunKeys, pack_apply
from sdnloop.wire.run_keys import agree

LOOP, H, D = "bench", 1.0, 1


class _Zero:
    """A delay law of zero: every copy is due on arrival, so one call releases it."""

    def __call__(self, k: int) -> float:
        return 0.0


def agreed(m: int) -> dict[str, LinkMacs]:
    """The link keys of plant, controller, one shaper of all ``m`` flows and actuator, agreed in memory."""
    import nacl.signing

    keys = {role: nacl.signing.SigningKey(bytes([i]) * 32)
            for i, role in enumerate(("plant", "controller", "pathsim", "actuator"), 1)}
    ring = Keyring({i: (role, k.verify_key) for i, (role, k) in enumerate(keys.items(), 1)})
    names = {"plant": ["plant"], "controller": ["controller"],
             "pathsim": [f"pathsim-{i}" for i in range(1, m + 1)], "actuator": ["actuator"]}
    runs = {role: RunKeys(LOOP, 1.0, ns, m, Identity(role, list(keys).index(role) + 1, keys[role]), ring)
            for role, ns in names.items()}
    agree(runs.values())
    return {role: run.macs for role, run in runs.items()}


def one_run(steps: int, m: int, macs: dict[str, LinkMacs] | None) -> float:
    """CPU seconds (process time) for ``steps`` commands of ``m`` copies through the cores."""
    get = (lambda role: macs[role]) if macs is not None else (lambda role: None)
    A_h, B_h = np.array([[0.5]]), np.array([[1.0]])
    plant = PlantCore(LOOP, Plant(A_h, B_h, np.array([1.0])), D, H, steps, macs=get("plant"))
    controller = ControllerCore(LOOP, PredictorPolicy(A_h, B_h, np.array([[-0.1]]), 0.0, D), m, steps,
                                macs=get("controller"))
    shaper = ShaperCore({i: Shaper(i, _Zero()) for i in range(1, m + 1)}, H, macs=get("pathsim"))
    actuator = Actuator(LOOP, m, 1, D, H, macs=get("actuator"))
    start = time.process_time()
    for k in range(steps):
        t = k * H
        sample = next(e for e in plant.on_tick(k, t) if isinstance(e, PublishSample))
        for e in controller.on_sample(sample.payload, t):
            if isinstance(e, PublishCopy):
                checked = shaper.check(e.flow, e.payload, t)
                assert checked is not None
                for r in shaper.on_copy(checked):
                    if isinstance(r, Release):
                        actuator.on_copy(r.payload, t, via=r.flow)
        dec = actuator.decide(k, (k + D) * H)
        plant.on_apply(pack_apply(LOOP, k, k, dec.t_deadline, dec.t_applied, dec.applied, dec.flow, dec.u,
                                  get("actuator")), (k + D) * H)
    cpu = time.process_time() - start
    assert actuator.counts["first"] == steps, actuator.counts  # every copy's tags passed
    return cpu


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m bench.bench_auth")
    parser.add_argument("--steps", type=int, default=5000, help="commands per run")
    parser.add_argument("--m", type=int, default=8, help="copies per command (flows)")
    parser.add_argument("--rounds", type=int, default=7, help="paired rounds (tagged, untagged)")
    args = parser.parse_args(argv)
    macs = agreed(args.m)
    one_run(200, args.m, macs)  # warm up both paths
    one_run(200, args.m, None)
    copies = args.steps * args.m
    shares = []
    for _ in range(args.rounds):
        tagged = one_run(args.steps, args.m, macs)
        bare = one_run(args.steps, args.m, None)
        shares.append((tagged - bare) / copies * 1e6)
    figures = {"steps": args.steps, "m": args.m, "rounds": args.rounds,
               "auth_us_per_copy_median": round(statistics.median(shares), 2),
               "auth_us_per_copy_rounds": [round(s, 2) for s in shares]}
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
