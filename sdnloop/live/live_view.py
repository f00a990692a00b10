"""The live view: a run's records served to Foxglove as they happen, with the series derived from them.

Two parts, as everywhere in sdnloop (a sans-IO core, a thin adapter):

- :class:`LiveSeries` is fed the records of a run (contract models or their dicts) and returns the
  derived messages an experimenter watches, ``[(topic, dict)]``, with no I/O and no clock:

  - ``/live/dropout_rate`` at every decision: the running rate of dropouts (applies with
    ``applied = false``, the network's and software's together, as the log counts them) with its
    interval as ``check`` computes one (:func:`sdnloop.check.dropout.dropout_interval`:
    Clopper-Pearson, on effective counts when the flows are correlated or bursty), against the
    theory ``p = prod_i (1 - F_i(dh))`` (proof of Theorem 1);
  - ``/live/delays/<i>`` every ``every`` copies of flow ``i``: the histogram of the delays ``d_k^i``
    its shaper drew, as a density per copy (lost copies count in the denominator), against the bin
    averages of the configured density ``F_i'``, which is the histogram's expectation;
  - ``/live/apply_error`` at every decision: ``|t_applied - t_deadline|`` in wall microseconds.

  It learns the scenario (``F_i``, ``d``, ``h``) and the time scale from ``/run/meta``; a new
  ``/run/meta`` starts it over (a replay's next pass).

- :class:`LiveView` serves every record offered to it, and those derived series, over Foxglove's
  WebSocket protocol (``foxglove-sdk``, the optional ``live`` extra: imported only here, only when a
  view is started). Channels carry the log's schemas and message encodings (ros2msg and CDR for the
  hot records, JSON for the others: :func:`sdnloop.log.records_cdr.schema_of`, the function the
  MCAP writer registers them with), one channel per topic (Foxglove's WebSocket
  player refuses two channels of one topic, so the sources the MCAP file keeps apart share a
  channel live), and every message's log time is its record's, so Foxglove's timeline is the
  MCAP file's. Clients reach the server through :class:`sdnloop.live.origin_gate.OriginGate`,
  which refuses a browser whose page comes from another site. :meth:`LiveView.offer` only appends
  to a bounded queue (the oldest record is dropped, and counted, when no one keeps up) and never
  raises: the caller's own work (the recorder writing the file, a replay publishing) never waits
  for the view and never fails with it.
  The view's thread shares the interpreter (the GIL) with the caller's, so it encodes nothing for a
  channel no client subscribed to, and while it is behind it takes at most :data:`CPU_SHARE` of a
  core: a burst it cannot serve (a recorder catching up on held batches) is dropped from the view
  rather than slowing the file.

The ``/live/*`` series are served live only, never logged: what they show comes from the file's
records, which ``sdnloop check`` and ``sdnloop plot`` judge and draw.
"""

from __future__ import annotations

import bisect
import collections
import math
import re
import sys
import threading
import time
from collections.abc import Iterable
from typing import Any
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

from pydantic import BaseModel, ConfigDict, Field
from pydantic_core import to_json

from sdnloop.cdr import HEADER as CDR_HEADER
from sdnloop.check.dropout import dropout_interval
from sdnloop.distributions import dropout_probability
from sdnloop.errors import InputError, SdnloopError
from sdnloop.impairments import dependence_time
from sdnloop.live.live_flag import parse_endpoint, require_live_extra, url_of
from sdnloop.live.origin_gate import BROWSER_BLOCKED_PORTS, OriginGate
from sdnloop.log.contract import (
    CONTRACT_VERSION,
    TOPIC_APPLY,
    TOPIC_META,
    TOPIC_MODELS,
    ActuatorApply,
    FlowShaped,
    RunMeta,
    flow_of_topic,
    flow_topic,
    model_for_topic,
    parse_record,
)
from sdnloop.log.records_cdr import CDR_MESSAGE_ENCODING, message_encoding_of, record_bytes, schema_of
from sdnloop.scenario import scenario_from_dict

#: The confidence of the running dropout interval, unless told otherwise (the demo's, 99.9 %).
DEFAULT_CONFIDENCE = 0.999
#: A delay histogram per flow is sent every this many copies of that flow (and once at the end).
DEFAULT_EVERY = 25
DEFAULT_BINS = 30
#: Records waiting for the view beyond which the oldest is dropped (counted in the report).
DEFAULT_QUEUE = 20_000
#: The most of one core the view's thread takes while it has a backlog (it shares the GIL with the
#: recorder's own thread): past it, the thread sleeps, and a backlog it cannot serve is dropped.
CPU_SHARE = 0.2
_SLICE_S = 0.002  # the view's thread checks its share after this much CPU time
#: Messages Foxglove's server holds per client before it drops that client's oldest (the recorder
#: receives a service's records in batches of up to a quarter second, so they come in bursts).
CLIENT_BACKLOG = 8192

TOPIC_LIVE_DROPOUT = "/live/dropout_rate"
TOPIC_LIVE_APPLY_ERROR = "/live/apply_error"
_LIVE_DELAYS = re.compile(r"^/live/delays/([1-9][0-9]{0,4})$")


def live_delays_topic(flow: int) -> str:
    """``/live/delays/<i>``: the delay histogram of flow ``i``."""
    return f"/live/delays/{int(flow)}"


_LIVE_CONFIG = ConfigDict(frozen=True, extra="forbid", strict=True, allow_inf_nan=False)


class LiveDropoutRate(BaseModel):
    """``/live/dropout_rate``: the running dropout rate after the decision of ``k``."""

    model_config = _LIVE_CONFIG
    k: int = Field(ge=0, description="the decision just made")
    decisions: int = Field(ge=1, description="decisions so far")
    dropouts: int = Field(ge=0, description="dropouts so far (applied = false: the network's and software's)")
    rate: float = Field(ge=0, le=1, description="dropouts / decisions")
    lo: float | None = Field(ge=0, le=1, description="Clopper-Pearson interval of the rate, lower end; "
                             "null while too few effective decisions (n / tau < 30)")
    hi: float | None = Field(ge=0, le=1, description="Clopper-Pearson interval of the rate, upper end")
    confidence: float = Field(gt=0, lt=1, description="the interval's confidence")
    tau: float = Field(ge=1, description="dependence time of the dropouts under the flows' model "
                                         "(1: i.i.d.); the interval is on the counts / tau")
    p: float = Field(ge=0, le=1, description="theory: p = prod_i (1 - F_i(d h))")


class LiveDelayHistogram(BaseModel):
    """``/live/delays/<i>``: the delays drawn on flow ``i`` so far, against the configured ``F_i'``."""

    model_config = _LIVE_CONFIG
    flow: int = Field(ge=1, le=65535)
    copies: int = Field(ge=0, description="copies of this flow shaped so far")
    lost: int = Field(ge=0, description="of which lost (no delay)")
    above: int = Field(ge=0, description="delivered copies whose delay lies beyond the last bin")
    edges: list[float] = Field(description="bin edges, model seconds (len(centers) + 1)")
    centers: list[float] = Field(description="bin centres, model seconds")
    density: list[float] = Field(description="recorded: copies in the bin / (copies * bin width)")
    model: list[float] = Field(description="configured: (F_i(right) - F_i(left)) / bin width, the "
                                           "expectation of density")
    deadline: float = Field(ge=0, description="d h, model seconds")
    due_rate: float = Field(ge=0, le=1, description="recorded share of copies with delay <= d h")
    due_model: float = Field(ge=0, le=1, description="configured: F_i(d h)")


class LiveApplyError(BaseModel):
    """``/live/apply_error``: how far from its deadline the decision of ``k`` was applied."""

    model_config = _LIVE_CONFIG
    k: int = Field(ge=0)
    error_us: float = Field(ge=0, description="|t_applied - t_deadline|, wall microseconds")
    applied: bool = Field(description="false on a dropout")


def live_model_for_topic(topic: str) -> type[BaseModel] | None:
    """The model (and so the schema) of a ``/live/*`` topic, else None."""
    if topic == TOPIC_LIVE_DROPOUT:
        return LiveDropoutRate
    if topic == TOPIC_LIVE_APPLY_ERROR:
        return LiveApplyError
    if _LIVE_DELAYS.match(topic):
        return LiveDelayHistogram
    return None


# -- the sans-IO core ---------------------------------------------------------------------------------

def _upper_edge(dist, dh: float) -> float:
    """Where a flow's histogram ends: the 99 % point of its delivered delays, kept between 1.25 dh
    (the deadline always shows) and 50 dh (a heavy tail does not squash the bins)."""
    floor, cap = 1.25 * dh, 50.0 * dh
    target = 0.99 * (1.0 - dist.loss)
    if float(dist.cdf(floor)) >= target:
        return floor
    lo, hi = floor, 2.0 * floor
    while float(dist.cdf(hi)) < target:
        if hi >= cap:
            return cap
        lo, hi = hi, 2.0 * hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if float(dist.cdf(mid)) < target else (lo, mid)
    return min(hi, cap)


class _FlowHistogram:
    """The running histogram of one flow's drawn delays (counts per bin, O(1) per copy)."""

    def __init__(self, flow: int, dist, dh: float, bins: int) -> None:
        self.flow = flow
        self.dh = dh
        upper = _upper_edge(dist, dh)
        self.width = upper / bins
        self.edges = [j * self.width for j in range(bins)] + [upper]
        cdf = [float(v) for v in dist.cdf(self.edges)]
        self.model = [(cdf[j + 1] - cdf[j]) / self.width for j in range(bins)]
        self.due_model = min(max(float(dist.cdf(dh)), 0.0), 1.0)
        self.counts = [0] * bins
        self.copies = self.lost = self.above = self.due = 0
        self.since_sent = 0

    def add(self, delay: float | None) -> None:
        self.copies += 1
        self.since_sent += 1
        if delay is None:
            self.lost += 1
            return
        if delay <= self.dh:
            self.due += 1
        if delay > self.edges[-1]:
            self.above += 1
        else:
            self.counts[min(bisect.bisect_right(self.edges, delay) - 1, len(self.counts) - 1)] += 1

    def message(self) -> dict[str, Any]:
        self.since_sent = 0
        n = self.copies
        return {"flow": self.flow, "copies": n, "lost": self.lost, "above": self.above,
                "edges": list(self.edges),
                "centers": [0.5 * (a + b) for a, b in zip(self.edges, self.edges[1:], strict=False)],
                "density": [c / (n * self.width) if n else 0.0 for c in self.counts],
                "model": list(self.model), "deadline": self.dh, "due_rate": self.due / n if n else 0.0,
                "due_model": self.due_model}


class LiveSeries:
    """The derived live series of one run: ``on_record(topic, record) -> [(topic, message)]``.

    Each message is a plain dict of its topic's model (:func:`live_model_for_topic`), built without
    validating it again (it is made of validated records and finite numbers; the tests validate).

    ``meta``: the run's ``/run/meta`` (else the first one fed); ``confidence``: of the dropout
    interval; ``every``: copies of a flow between two of its histograms; ``bins``: per histogram.
    ``problem`` says why nothing is derived (a meta whose scenario cannot be rebuilt here).
    """

    def __init__(self, meta: RunMeta | dict | None = None, *, confidence: float = DEFAULT_CONFIDENCE,
                 every: int = DEFAULT_EVERY, bins: int = DEFAULT_BINS) -> None:
        if not 0 < confidence < 1:
            raise InputError(f"confidence: expected a number in (0, 1), got {confidence!r}")
        if every < 1 or bins < 1:
            raise InputError(f"every, bins: expected integers >= 1, got {every!r}, {bins!r}")
        self.confidence = confidence
        self.every = every
        self.bins = bins
        self.problem: str | None = None
        self.m = 0
        self._ready = False
        if meta is not None:
            self.on_record(TOPIC_META, meta)

    def _start(self, meta: RunMeta) -> None:
        self._ready = False
        self.decisions = self.dropouts = 0
        self.time_scale = meta.time_scale
        try:
            sc = scenario_from_dict(meta.scenario)
            dists = sc.distributions()
        except SdnloopError as exc:
            self.problem = f"/run/meta: {exc}"
            return
        self.problem = None
        self.m = len(dists)
        self.dh = sc.d * sc.h
        self.p = min(max(float(dropout_probability(dists, self.dh)), 0.0), 1.0)
        self.tau = dependence_time(sc.processes(), self.dh)  # 1 at once for i.i.d. flows
        # a copy's own law (the link's time in), which its shaped record's delay follows
        self.flows = {i: _FlowHistogram(i, pr.copy_law, self.dh, self.bins)
                      for i, pr in enumerate(sc.processes(), 1)}
        self._ready = True

    def on_record(self, topic: str, record: BaseModel | dict[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        """The derived messages this record brings (often none)."""
        if topic == TOPIC_META:
            meta = parse_record(topic, record)
            assert isinstance(meta, RunMeta)
            self._start(meta)
            return []
        if not self._ready:
            return []
        if topic == TOPIC_APPLY:
            apply = parse_record(topic, record)
            assert isinstance(apply, ActuatorApply)
            return self._on_apply(apply)
        flow = flow_of_topic(topic)
        if flow is not None and flow in self.flows:
            shaped = parse_record(topic, record)
            assert isinstance(shaped, FlowShaped)
            if shaped.duplicate:  # a duplicate's delay is not one of the flow's copies' draws
                return []
            hist = self.flows[flow]
            hist.add(shaped.delay)
            if hist.since_sent >= self.every:
                return [(live_delays_topic(flow), hist.message())]
        return []

    def _on_apply(self, apply: ActuatorApply) -> list[tuple[str, dict[str, Any]]]:
        self.decisions += 1
        self.dropouts += not apply.applied
        interval = dropout_interval(self.dropouts, self.decisions, self.confidence, self.tau)
        lo, hi = interval[:2] if interval is not None else (None, None)
        rate = {"k": apply.k, "decisions": self.decisions, "dropouts": self.dropouts,
                "rate": self.dropouts / self.decisions, "lo": lo, "hi": hi, "confidence": self.confidence,
                "tau": self.tau, "p": self.p}
        error_us = abs(apply.t_applied - apply.t_deadline) * self.time_scale * 1e6
        error = {"k": apply.k, "error_us": error_us if math.isfinite(error_us) else 0.0,
                 "applied": apply.applied}
        return [(TOPIC_LIVE_DROPOUT, rate), (TOPIC_LIVE_APPLY_ERROR, error)]

    def finish(self) -> list[tuple[str, dict[str, Any]]]:
        """At the end of the run: the histogram of every flow that has copies not yet sent."""
        if not self._ready:
            return []
        return [(live_delays_topic(i), h.message()) for i, h in self.flows.items() if h.since_sent]


# -- the adapter: a Foxglove WebSocket server --------------------------------------------------------

class _Listener:
    """Counts the clients that subscribed (foxglove's ServerListener callbacks, called by the
    server's threads; the view offers no capability that would call the others)."""

    def __init__(self) -> None:
        self.clients: set[int] = set()
        self.subscriptions = 0

    def on_subscribe(self, client, channel) -> None:
        self.clients.add(client.id)
        self.subscriptions += 1

    def on_unsubscribe(self, client, channel) -> None:
        self.subscriptions = max(self.subscriptions - 1, 0)


class LiveView:
    """A Foxglove WebSocket server fed through a bounded queue by :meth:`offer`.

    One thread takes the offered records, logs each on its topic's channel (every channel of the
    contract and of the live series is made at once, for ``flows`` flows, so a client sees them all
    when it connects), and logs what :class:`LiveSeries` derives. ``close()`` serves what is
    queued and the last histograms, lets subscribed clients receive them, stops the server and
    returns the report.
    """

    def __init__(self, host: str, port: int, *, flows: int = 0, name: str = "sdnloop",
                 confidence: float = DEFAULT_CONFIDENCE, every: int = DEFAULT_EVERY,
                 queue_size: int = DEFAULT_QUEUE, linger_s: float = 0.5, origins: Iterable[str] = ()) -> None:
        require_live_extra()
        import foxglove

        self._foxglove = foxglove
        self.series = LiveSeries(confidence=confidence, every=every)
        self._listener = _Listener()
        self._context = foxglove.Context()
        self._channels: dict[str, Any] = {}
        self._cdr: dict[str, Any] = {}  # the channels whose messages are CDR
        # Every channel the run will use is made before the server starts, so each client learns of
        # them all when it connects: a channel made while a client is connected is advertised to it
        # before foxglove-sdk (0.30) knows it, and a subscription sent at once is refused
        # ("unknown channel"), that client then never getting the channel's messages.
        for topic in (*TOPIC_MODELS, TOPIC_LIVE_DROPOUT, TOPIC_LIVE_APPLY_ERROR):
            self._channel(topic)
        self._channels_of_flows(flows)
        # Clients reach the server through the gate, which refuses browsers of other sites
        # (foxglove-sdk does not check a WebSocket's Origin); the server itself listens on a
        # loopback port browsers never connect to.
        self._refused_seen: set[str | None] = set()
        self._prog = name
        self._server = self._start_server(foxglove, name)
        app = urlsplit(self._server.app_url() or "")  # foxglove-sdk's, for its server behind the gate
        app_origin = [f"{app.scheme}://{app.netloc}"] if app.netloc else []
        try:  # Foxglove's web app is let in: the view announces it
            self._gate = OriginGate(host, port, self._server.port, [*origins, *app_origin],
                                    on_refused=self._on_refused)
        except BaseException:
            self._server.stop()
            raise
        self.host, self.port = host, self._gate.port
        self.url = url_of(host, self.port)
        query = [(k, self.url if k == "ds.url" else v)
                 for k, v in parse_qsl(app.query, keep_blank_values=True)]
        self.app_url = urlunsplit(app._replace(query=urlencode(query)))
        self.linger_s = linger_s
        self._queue: collections.deque = collections.deque(maxlen=queue_size)
        self.offered = self.taken = self.served = self.derived = self.errors = self.offer_errors = 0
        self.first_error: str | None = None
        self._last_log_ns = 0
        self._closed = False
        self._stop = threading.Event()
        self._report: dict[str, Any] | None = None
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    def _start_server(self, foxglove: Any, name: str) -> Any:
        """foxglove-sdk's server on the first free port of :data:`BROWSER_BLOCKED_PORTS`, on loopback."""
        for inner in BROWSER_BLOCKED_PORTS:
            try:
                return foxglove.start_server(name=name, host="127.0.0.1", port=inner, context=self._context,
                                             server_listener=self._listener,  # type: ignore[arg-type]
                                             message_backlog_size=CLIENT_BACKLOG)
            except RuntimeError:  # taken: the next
                continue
        raise InputError(f"--foxglove: no loopback port free for the view's own server among "
                         f"{', '.join(map(str, BROWSER_BLOCKED_PORTS))} (ports browsers never connect to)")

    def _on_refused(self, origin: str | None) -> None:
        """The gate's thread: say once per origin that a browser was refused, and how to let it in."""
        if origin not in self._refused_seen:
            self._refused_seen.add(origin)
            print(f"{self._prog}: live view: refused a browser from origin {origin!r} (HTTP 403); to let "
                  f"it in: --foxglove-origin {origin}", file=sys.stderr, flush=True)

    # -- the caller's side: never waits, never raises --------------------------------------------------
    def offer(self, topic: str, record: BaseModel | dict[str, Any], log_time_ns: int,
              data: bytes | None = None) -> None:
        """Queue a record for the view (the oldest queued one goes if the queue is full); ``data``:
        its bytes as the log holds them (served as they are), else the record's own JSON."""
        try:
            if not self._closed:
                self._queue.append((topic, record, log_time_ns, data))
                self.offered += 1
        except Exception:  # the caller's work goes on whatever happens here
            self.offer_errors += 1

    def close(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """Serve what is queued, then stop the server; the report. Idempotent; never raises."""
        if self._report is not None:
            return self._report
        self._closed = True
        self._stop.set()
        self._thread.join(timeout_s)
        drained = not self._thread.is_alive()
        try:
            if self._listener.subscriptions and self.linger_s > 0:
                time.sleep(self.linger_s)  # the server sends each client's queue on its own threads
            self._server.stop()
            self._gate.close()
        except Exception as exc:
            self._note_error(exc)
        self._report = self.report()
        if not drained:
            self._report["not_drained"] = len(self._queue)
        return self._report

    def report(self) -> dict[str, Any]:
        """What was served: records, derived messages, records dropped because no one kept up."""
        report = {"url": self.url, "records": self.served, "derived": self.derived,
                  "dropped": max(self.offered - self.taken - len(self._queue), 0),
                  "errors": self.errors + self.offer_errors,
                  "clients": len(self._listener.clients), "refused": self._gate.refused}
        if self.first_error is not None:
            report["first_error"] = self.first_error
        if self.series.problem is not None:
            report["no_derived_series"] = self.series.problem
        return report

    def announce(self, prog: str) -> None:
        self._prog = prog
        print(f"{prog}: live view on {self.url} (Foxglove: Open connection, Foxglove WebSocket; "
              f"or {self.app_url})", file=sys.stderr, flush=True)

    # -- the view's thread -------------------------------------------------------------------------------
    def _run(self) -> None:
        slice_start = time.thread_time()
        while True:
            try:
                topic, record, log_ns, data = self._queue.popleft()
            except IndexError:
                if self._stop.is_set():
                    break
                time.sleep(0.005)
                slice_start = time.thread_time()
                continue
            self.taken += 1
            try:
                self._serve(topic, record, log_ns, data)
            except Exception as exc:  # a bad record costs its message, not the view
                self._note_error(exc)
            if self.taken % 16 == 0:
                used = time.thread_time() - slice_start
                if used >= _SLICE_S:
                    if self._queue and not self._stop.is_set():  # behind: the caller's thread goes first
                        time.sleep(used * (1.0 - CPU_SHARE) / CPU_SHARE)
                    slice_start = time.thread_time()
        try:
            for topic, message in self.series.finish():
                self._log_derived(topic, message, self._last_log_ns)
        except Exception as exc:
            self._note_error(exc)

    def _serve(self, topic: str, record: BaseModel | dict[str, Any], log_ns: int, data: bytes | None) -> None:
        rec = parse_record(topic, record)
        if topic == TOPIC_META:  # flows beyond those the view was made for (made late: see __init__)
            assert isinstance(rec, RunMeta)
            flows = rec.scenario.get("flows")
            self._channels_of_flows(len(flows) if isinstance(flows, list) else 0)
        channel = self._channel(topic)
        if channel.has_sinks():  # a subscribed client: the MCAP message's very bytes
            # (a replayed log of sdnloop-log/2 holds JSON where the channel is CDR: encoded for it)
            fits = data is not None and (data[:4] == CDR_HEADER) == (channel is self._cdr.get(topic))
            channel.log(data if fits else record_bytes(rec), log_time=log_ns)
        self.served += 1
        self._last_log_ns = max(self._last_log_ns, log_ns)
        for derived_topic, message in self.series.on_record(topic, rec):
            self._log_derived(derived_topic, message, log_ns)

    def _log_derived(self, topic: str, message: dict[str, Any], log_ns: int) -> None:
        channel = self._channel(topic)
        if channel.has_sinks():
            channel.log(to_json(message, inf_nan_mode="null"), log_time=log_ns)
        self.derived += 1

    def _channels_of_flows(self, m: int) -> None:
        for i in range(1, min(m, 65535) + 1):
            self._channel(flow_topic(i))
            self._channel(live_delays_topic(i))

    def _channel(self, topic: str):
        channel = self._channels.get(topic)
        if channel is None:
            model: type[BaseModel] | None = model_for_topic(topic)
            metadata = {"contract": CONTRACT_VERSION}
            if model is None:
                model = live_model_for_topic(topic)
                metadata = {"served": "live only, not logged"}
            if model is None:
                raise InputError(f"live view: {topic!r} is in neither the log contract nor the live series")
            name, encoding, text = schema_of(model)
            schema = self._foxglove.Schema(name=name, encoding=encoding, data=text)
            message_encoding = message_encoding_of(model)
            channel = self._foxglove.Channel(topic, schema=schema, message_encoding=message_encoding,
                                             context=self._context, metadata=metadata)
            self._channels[topic] = channel
            if message_encoding == CDR_MESSAGE_ENCODING:
                self._cdr[topic] = channel
        return channel

    def _note_error(self, exc: BaseException) -> None:
        self.errors += 1
        if self.first_error is None:
            self.first_error = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]


def serve_live(endpoint: str, prog: str, **options: Any) -> LiveView:
    """Parse ``--foxglove``'s value, start the view and say on stderr where to open it."""
    host, port = parse_endpoint(endpoint)
    view = LiveView(host, port, **options)
    view.announce(prog)
    return view
