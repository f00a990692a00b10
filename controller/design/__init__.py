"""The design core (the paper's Section III): from a sampled plant and the flows to a checked gain.

- :mod:`.riccati`: Lemma 1's delay-dependent DARE, its gain and predictor;
  :mod:`.augmented` checks it independently on the augmented state.
- :mod:`.second_moment`: the mean-square operator of the real loop and ``E|x_k|^2``.
- :mod:`.pmax`: the maximum dropout rate ``p_max`` (Lemma 2, Theorems 1 and 4), one module per method.
- :mod:`.robust`: Theorem 3's test for every dropout rate in ``[0, p_hat]``.
- :mod:`.sampling_bounds`, :mod:`.hset`: the sampling periods that can be stabilized (Theorem 2).
- :mod:`.loop_design`: :class:`LoopDesign`, the one source of ``A_h, B_h, p, p_max, K``.
"""
