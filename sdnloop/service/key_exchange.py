"""The run's key agreement over Zenoh: announce this process's link key, take its peers'.

The rule (what an announcement is, which are taken, how a link's key is derived) is
:class:`sdnloop.wire.RunKeys`; this adapter only moves its bytes. Each process answers queries on
``sdnloop/<loop>/keys/<name>`` for each of its names with its signed announcement, and puts it
there once, so a peer already running takes a restarted process's new key at once; it subscribes
to ``sdnloop/<loop>/keys/*`` and asks every queryable there until every peer's announcement is
taken. A process that is not the plant first waits for the plant's, whose run id its own repeat.
"""

from __future__ import annotations

import time

import zenoh

from sdnloop.service.stop import StopFlag
from sdnloop.wire import RunKeys, keys_all_key, keys_key

#: Seconds between two asks for the announcements still missing.
ASK_EVERY_S = 0.2


class KeyExchange:
    """Announces ``keys`` (a :class:`RunKeys`) on ``session`` and feeds it the peers' announcements."""

    def __init__(self, session: zenoh.Session, keys: RunKeys) -> None:
        self.session, self.keys = session, keys
        self._declared: list = []
        self._announced = False
        self._all = keys_all_key(keys.loop)
        self._declared.append(session.declare_subscriber(self._all, self._on_sample))
        if not keys.needs_plant:
            self._announce()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.keys.on_announcement(sample.payload.to_bytes())

    def _announce(self) -> None:
        self._announced = True
        for name in self.keys.names:
            payload = self.keys.announcement(name)
            key = keys_key(self.keys.loop, name)

            # on its own key, not the query's (a wildcard): an ACL allows a reply under its names only
            def reply(query: zenoh.Query, payload: bytes = payload, key: str = key) -> None:
                query.reply(key, payload)

            self._declared.append(self.session.declare_queryable(key, reply))
            self.session.put(key, payload)  # for the peers already waiting on the subscriber

    def _ask(self) -> None:
        # every queryable, every reply: an impostor's answer must not hide the genuine one
        for reply in self.session.get(self._all, timeout=0.5, target=zenoh.QueryTarget.ALL,
                                      consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                self.keys.on_announcement(reply.ok.payload.to_bytes())

    def wait_for_plant(self, timeout_s: float, stop: StopFlag) -> bool:
        """Ask until the plant's announcement is taken (``t0`` and the run id known), at most
        ``timeout_s``; whether it was."""
        end = time.monotonic() + max(timeout_s, 0.0)
        while self.keys.needs_plant and time.monotonic() < end and not stop.is_set():
            self._ask()
            if self.keys.needs_plant:
                stop.wait(min(ASK_EVERY_S, max(end - time.monotonic(), 0.0)))
        return not self.keys.needs_plant

    def wait(self, timeout_s: float, stop: StopFlag) -> list[str]:
        """Ask until the plant's run id is known (then announce) and every peer's key is taken, at
        most ``timeout_s``; the peers still missing (empty: all taken)."""
        end = time.monotonic() + max(timeout_s, 0.0)
        while True:
            if not self.keys.needs_plant and not self._announced:
                self._announce()
            missing = (["plant"] if self.keys.needs_plant else []) + self.keys.missing()
            if not missing or time.monotonic() >= end or stop.is_set():
                return missing
            self._ask()
            if self.keys.needs_plant or self.keys.missing():
                stop.wait(min(ASK_EVERY_S, max(end - time.monotonic(), 0.0)))

    def close(self) -> None:
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared.clear()
