"""Each copy's delay as a function of the run's seed, its flow and its k: ``d_k^i = D(seed, i, k)``.

Section II: the delays ``d_k^i ~ F_i`` are independent across packets and flows. Drawn in the order
copies arrive (one stream per flow), any traffic that reaches a shaper (junk, a duplicate, a
replayed copy) would use up draws and shift the delay of every later genuine copy, and a restarted
shaper would repeat the run's delays from its first copy on. Instead the delays of flow ``i`` come
in blocks of ``BLOCK`` consecutive ``k``: block ``b`` is drawn from its own generator, seeded with
``(seed, STREAM + i, b)`` (numpy's ``SeedSequence``: distinct entropy gives independent streams),
and ``d_k^i`` is entry ``k mod BLOCK`` of block ``k // BLOCK``. A copy's delay thus depends on
``(seed, i, k)`` only: drawn once, the same whoever asks, in whatever order, in the live shaper and
in ``simulate`` alike. A duplicate's delay (a flow with ``duplicate``) is a function of
``(seed, i, k)`` too, from its own streams ``(seed, DUPLICATE_STREAM + i, b)``; a trace flow's is
the trace's entry for ``k`` (:meth:`sdnloop.traces.DelayTrace.at`).
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable, Sequence

import numpy as np

from sdnloop.distributions import DelayDistribution
from sdnloop.impairments import FlowProcess
from sdnloop.wire import MAX_COUNTER as MAX_K  # the largest k a packet can carry

BLOCK = 256  # delays per generator: one numpy call per BLOCK copies of a flow
STREAM = 1000  # entropy offset of the flows' streams (the plant's noise uses others)
DUPLICATE_STREAM = 2000  # entropy offset of the duplicates' streams
CACHED_BLOCKS = 4  # blocks kept per flow: copies of a few hundred consecutive k are in flight at most


class KeyedDelays:
    """The delays of one flow, ``delays(k)``: a pure function of ``(seed, flow, k)``; and
    ``duplicate(k)`` its duplicate's (``inf``: none)."""

    def __init__(self, dist: DelayDistribution | FlowProcess, seed: int, flow: int) -> None:
        if flow < 1:
            raise ValueError(f"flow: expected a flow number >= 1, got {flow}")
        if seed < 0:
            raise ValueError(f"seed: expected an integer >= 0, got {seed}")
        self.dist = dist
        self.seed = int(seed)
        self.flow = int(flow)
        self._blocks = _Blocks(lambda rng: dist.sample_copies(rng, BLOCK) if isinstance(dist, FlowProcess)
                               else dist.sample(rng, BLOCK), [self.seed, STREAM + self.flow])
        self._duplicates = None
        if isinstance(dist, FlowProcess) and dist.duplicate > 0:
            self._duplicates = _Blocks(lambda rng: dist.sample_duplicates(rng, BLOCK),
                                       [self.seed, DUPLICATE_STREAM + self.flow])
        self._trace = dist.trace if isinstance(dist, FlowProcess) else None

    def __call__(self, k: int) -> float:
        """``d_k`` of this flow (``inf``: the copy is lost)."""
        _check_k(k)
        return self._trace.at(k) if self._trace is not None else self._blocks(k)

    def duplicate(self, k: int) -> float:
        """The delay of copy ``k``'s duplicate (``inf``: it has none, or it is lost)."""
        _check_k(k)
        return math.inf if self._duplicates is None else self._duplicates(k)

    @property
    def duplicates(self) -> bool:
        return self._duplicates is not None

    def first(self, n: int) -> np.ndarray:
        """``d_0 .. d_{n-1}`` (what a run of ``n`` commands draws on this flow)."""
        return np.array([self(k) for k in range(n)], dtype=float)


class _Blocks:
    """Entry ``k mod BLOCK`` of block ``k // BLOCK``, block ``b`` drawn by ``draw`` from the generator
    seeded ``(*entropy, b)``; the last few blocks kept."""

    def __init__(self, draw: Callable[[np.random.Generator], np.ndarray], entropy: list[int]) -> None:
        self._draw = draw
        self._entropy = entropy
        self._blocks: OrderedDict[int, list[float]] = OrderedDict()

    def __call__(self, k: int) -> float:
        b, i = divmod(k, BLOCK)
        block = self._blocks.get(b)
        if block is None:
            rng = np.random.default_rng([*self._entropy, b])
            block = self._blocks[b] = self._draw(rng).tolist()
            if len(self._blocks) > CACHED_BLOCKS:
                self._blocks.popitem(last=False)
        return block[i]


def _check_k(k: int) -> None:
    if not 0 <= k <= MAX_K:
        raise ValueError(f"k: expected an integer in 0..{MAX_K}, got {k}")


class ReplayedDelays:
    """The delays a logged run drew, ``delays[k]`` (``inf`` past the recording or where it holds none),
    and its duplicates' ``duplicate(k)``: lets ``resim`` drive the unmodified shaper with a run's
    realisations (the recorded delays hold the link's transmission time already)."""

    def __init__(self, delays: Sequence[float] | np.ndarray,
                 duplicates: Sequence[float] | np.ndarray | None = None) -> None:
        self._delays = np.asarray(delays, dtype=float)
        self._dups = None if duplicates is None else np.asarray(duplicates, dtype=float)

    def __call__(self, k: int) -> float:
        return float(self._delays[k]) if 0 <= k < self._delays.size else float("inf")

    def duplicate(self, k: int) -> float:
        d = self._dups
        return float(d[k]) if d is not None and 0 <= k < d.size else float("inf")

    @property
    def duplicates(self) -> bool:
        return self._dups is not None and bool(np.isfinite(self._dups).any())
