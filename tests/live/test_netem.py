"""pathsim.netns / udp_probe / netem: namespace + veth plumbing, netem detection, spec -> netem mapping.

Root-only parts create their own namespaces with random names and always delete them; traffic
flows only between those namespaces (169.254.x.y addresses that exist nowhere else) or on 127.0.0.1.
"""

from __future__ import annotations

import json
import math
import secrets
import threading

import numpy as np
import pytest
from helpers import ONE_AT_A_TIME
from scipy import stats

from pathsim import udp_probe
from pathsim.netem import (
    MAX_JITTER_S,
    NETEM_DIST_SCALE,
    NetemFlows,
    NetemUnavailable,
    NetemUnsupported,
    load_dist_table,
    netem_available,
    netem_plan,
)
from pathsim.netns import (
    FlowLinks,
    NetnsError,
    existing_namespaces,
    in_namespace,
    netns_unavailable_reason,
    run,
)
from sdnloop.distributions import parse_delay

pytestmark = ONE_AT_A_TIME  # namespaces, veth links and tc, and a probe's round trips timed

NETNS_REASON = netns_unavailable_reason()
needs_netns = pytest.mark.skipif(NETNS_REASON is not None, reason=NETNS_REASON or "")


def _netem_reason() -> str:
    status = netem_available()
    return status.reason


def _tables_reason() -> str | None:
    try:
        load_dist_table("normal")
        load_dist_table("pareto")
    except NetemUnavailable as exc:
        return str(exc)
    return None


TABLES_REASON = _tables_reason()
needs_tables = pytest.mark.skipif(TABLES_REASON is not None, reason=TABLES_REASON or "")


def _prefix() -> str:
    return f"sdnt{secrets.token_hex(2)}"


def _ours(prefix: str) -> set[str]:
    return {ns for ns in existing_namespaces() if ns.startswith(prefix)}


# --- udp probe (loopback, no privileges) -------------------------------------------------------


def test_udp_probe_round_trips_on_loopback():
    ports: list[int] = []

    class _Port:
        def write(self, text):
            if text.strip().isdigit():
                ports.append(int(text))

        def flush(self):
            pass

    server = threading.Thread(target=udp_probe.serve, args=("127.0.0.1", 0, 40, 2.0, 20.0, _Port()),
                              daemon=True)
    server.start()
    for _ in range(200):  # bounded wait for the port line
        if ports:
            break
        threading.Event().wait(0.01)
    assert ports, "echo did not bind"
    rtt = udp_probe.probe("127.0.0.1", ports[0], count=40, interval_s=0.001, timeout_s=1.0)
    server.join(timeout=10)
    assert len(rtt) == 40 and all(r is not None and 0 < r < 1.0 for r in rtt)


def test_udp_probe_marks_unanswered_datagrams_lost():
    # nothing listens on this freshly freed port: every datagram goes unanswered
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rtt = udp_probe.probe("127.0.0.1", port, count=5, interval_s=0.001, timeout_s=0.2)
    assert rtt == [None] * 5


# --- namespaces and veth pairs (root) -----------------------------------------------------------


@needs_netns
def test_flow_links_carry_udp_between_namespaces_and_are_removed():
    prefix = _prefix()
    links = FlowLinks(3, prefix=prefix)
    try:
        with links:
            assert _ours(prefix) == {links.ns_tx, links.ns_rx}
            for link in links.links:
                ends = ((link.ns_tx, link.dev_tx, link.addr_tx), (link.ns_rx, link.dev_rx, link.addr_rx))
                for ns, dev, addr in ends:
                    info = json.loads(run(in_namespace(ns, ["ip", "-j", "addr", "show", "dev", dev])).stdout)
                    assert [a["local"] for a in info[0]["addr_info"] if a["family"] == "inet"] == [addr]
                rtt = _round_trips(link)
                assert all(r is not None for r in rtt), f"flow {link.flow} lost datagrams"
            # the addresses exist only inside our namespaces, not on the host
            host = json.loads(run(["ip", "-j", "addr"]).stdout)
            host_addrs = {a["local"] for iface in host for a in iface.get("addr_info", [])}
            ours = {a for link in links.links for a in (link.addr_tx, link.addr_rx)}
            assert not host_addrs & ours
    finally:
        links.close()
    assert _ours(prefix) == set()


def _round_trips(link):
    from pathsim.netns import round_trips

    return round_trips(link, count=30, interval_s=0.001, timeout_s=1.0)


@needs_netns
def test_flow_links_are_removed_when_the_body_fails():
    prefix = _prefix()
    links = FlowLinks(2, prefix=prefix)
    try:
        with pytest.raises(RuntimeError, match="boom"), links:
            assert len(_ours(prefix)) == 2
            raise RuntimeError("boom")
    finally:
        links.close()
    assert _ours(prefix) == set()


@needs_netns
def test_a_failed_create_removes_what_it_made():
    prefix = _prefix()
    links = FlowLinks(1, prefix=prefix)
    run(["ip", "netns", "add", links.ns_rx])  # squat the receiver's name: its creation must fail
    try:
        with pytest.raises(NetnsError, match="ip netns add"):
            links.create()
        assert _ours(prefix) == {links.ns_rx}  # only the squatter remains; the sender ns was removed
    finally:
        links.close()
        run(["ip", "netns", "del", links.ns_rx], check=False)
    assert _ours(prefix) == set()


def test_flow_count_is_checked():
    with pytest.raises(NetnsError, match="expected 1 to 254 flows"):
        FlowLinks(0)
    with pytest.raises(NetnsError, match="expected 1 to 254 flows"):
        FlowLinks(255)


# --- netem detection ------------------------------------------------------------------------


def test_netem_detection_says_clearly_why_not_and_the_backend_refuses_in_one_line():
    status = netem_available()
    assert bool(status) == status.available
    if status:
        assert status.reason == ""
        return
    assert status.reason and "\n" not in status.reason
    if NETNS_REASON is None and "qdisc" in status.reason:
        # a kernel without sch_netem: the probe repeats tc's own answer
        assert "Specified qdisc kind is unknown" in status.reason
    prefix = _prefix()
    flows = NetemFlows([parse_delay("const:value=0.01")], prefix=prefix)
    with pytest.raises(NetemUnavailable) as info:
        flows.create()
    assert str(info.value) == f"netem backend: {status.reason}"
    if NETNS_REASON is None:
        assert _ours(prefix) == set()


# --- mapping specs onto netem -----------------------------------------------------------------


def test_exact_mappings():
    assert netem_plan(parse_delay("const:value=0.02")).args == ["delay", "20000.000us", "limit", "10000"]
    plan = netem_plan(parse_delay("uniform:low=0.02,high=0.04,loss=0.05"), flow=2)
    assert plan.args == ["delay", "30000.000us", "10000.000us", "loss", "random", "5%", "limit", "10000"]
    assert plan.ks_distance == 0.0 and plan.flow == 2
    t = np.linspace(0, 0.05, 101)
    np.testing.assert_allclose(plan.cdf(t), parse_delay("uniform:low=0.02,high=0.04,loss=0.05").cdf(t),
                               atol=1e-12)


@needs_tables
def test_pareto_table_is_shape_3_in_the_form_the_mapping_assumes():
    """iproute2's table: entry_j = rint((4/3)(u_j^{-1/3} - 1.5) * 8192) capped at 32767, u_j = j/4096."""
    table = load_dist_table("pareto")
    u = np.arange(65536, 0, -16) / 65536
    formula = np.minimum(np.rint((4 / 3) * (u ** (-1 / 3) - 1.5) * NETEM_DIST_SCALE), 32767)
    np.testing.assert_array_equal(np.sort(table), np.sort(formula))


@needs_tables
def test_normal_table_is_a_standard_normal():
    t = np.sort(load_dist_table("normal") / NETEM_DIST_SCALE)
    assert stats.kstest(t, stats.norm.cdf).statistic < 0.002


@needs_tables
@pytest.mark.parametrize(("spec", "table", "max_ks"), [
    ("normal:mean=0.03,std=0.005", "normal", 0.001),
    ("pareto:scale=0.004,shape=3,loss=0.01", "pareto", 0.012),  # the 1.1 % tail capped at 4.5 scale
])
def test_table_mappings_and_their_distance_to_the_spec(spec, table, max_ks):
    dist = parse_delay(spec)
    plan = netem_plan(dist)
    assert plan.table == table and f"distribution {table}" in " ".join(plan.args)
    assert 0 < plan.ks_distance < max_ks
    # netem's law by simulating tabledist: MU + JITTER * entry / 8192, clipped at 0
    rng = np.random.default_rng(0)
    draws = np.maximum(0, plan.latency_s + plan.jitter_s * rng.choice(load_dist_table(table), 20000) / 8192)
    assert stats.kstest(draws, plan.delivered_cdf).pvalue > 1e-3
    assert stats.kstest(draws, dist.delivered_cdf).statistic < max_ks + 0.02


@pytest.mark.parametrize(("spec", "needle"), [
    ("exp:rate=2", "use the software shaper for exp"),
    ("gamma:shape=2,rate=3", "use the software shaper for gamma"),
    ("lognormal:mu=-3,sigma=0.5", "use the software shaper for lognormal"),
    ("shifted_exp:shift=0.01,rate=100", "use the software shaper for shifted_exp"),
    ("pareto:scale=0.01,shape=2.5", "netem's pareto table has shape 3, got shape=2.5"),
    ("uniform:low=0,high=5", f"exceeds netem's {MAX_JITTER_S:.3f} s"),
])
def test_inexpressible_specs_are_refused_clearly(spec, needle):
    with pytest.raises(NetemUnsupported) as info:
        netem_plan(parse_delay(spec), flow=3)
    assert str(info.value).startswith(f"flow 3: netem cannot express {parse_delay(spec).spec!r}: ")
    assert needle in str(info.value) and "\n" not in str(info.value)


@needs_tables
def test_a_normal_with_mass_below_zero_is_refused_since_netem_clips():
    with pytest.raises(NetemUnsupported, match=r"off in Kolmogorov distance \(limit 0.02"):
        netem_plan(parse_delay("normal:mean=0.01,std=0.01"))


def test_refusal_happens_before_anything_is_created():
    prefix = _prefix()
    with pytest.raises(NetemUnsupported, match="flow 2"):
        NetemFlows([parse_delay("const:value=0.01"), parse_delay("exp:rate=1")], prefix=prefix)
    if NETNS_REASON is None:
        assert _ours(prefix) == set()


@needs_netns
@needs_tables
@pytest.mark.parametrize("spec", ["const:value=0.02", "uniform:low=0.02,high=0.04,loss=0.05",
                                  "normal:mean=0.03,std=0.005", "pareto:scale=0.004,shape=3,loss=0.01"])
def test_tc_accepts_the_netem_arguments(spec):
    """tc parses netem options (and loads tables) in user space before asking the kernel, so even
    without sch_netem the only acceptable failure is the kernel's 'unknown qdisc kind'."""
    ns = f"{_prefix()}-tc"
    run(["ip", "netns", "add", ns])
    try:
        proc = run(in_namespace(ns, ["tc", "qdisc", "add", "dev", "lo", "root", "netem",
                                     *netem_plan(parse_delay(spec)).args]), check=False)
        assert proc.returncode == 0 or "Specified qdisc kind is unknown" in proc.stderr, proc.stderr
    finally:
        run(["ip", "netns", "del", ns], check=False)


# --- the backend on a kernel with netem (skipped here with the reason) -----------------------


@pytest.mark.skipif(not netem_available(), reason=_netem_reason() or "netem available")
def test_recorded_delays_match_the_configured_netem_distribution():
    specs = ["const:value=0.02", "uniform:low=0.02,high=0.04,loss=0.05", "normal:mean=0.03,std=0.005"]
    prefix = _prefix()
    n = 400
    with NetemFlows([parse_delay(s) for s in specs], prefix=prefix) as flows:
        baseline = flows.measure(1, count=20, interval_s=0.002)  # warm-up, and ARP resolved
        assert np.all(np.isfinite(baseline))
        for flow, plan in enumerate(flows.plans, start=1):
            rtt = flows.measure(flow, count=n, interval_s=0.002, timeout_s=2.0)
            lost = int(np.isinf(rtt).sum())
            ci = stats.binomtest(lost, n).proportion_ci(confidence_level=0.999)
            assert ci.low <= plan.loss <= ci.high
            got = rtt[np.isfinite(rtt)]
            assert np.all(plan.delivered_cdf(got) > 0)  # never faster than netem's shortest delay
            # the return path adds well under 1 ms: allow the CDF that much slack
            d = stats.kstest(got, plan.delivered_cdf).statistic
            shifted = stats.kstest(got - 5e-4, plan.delivered_cdf).statistic
            assert min(d, shifted) < 1.95 / math.sqrt(got.size) + 0.05
    assert _ours(prefix) == set()
