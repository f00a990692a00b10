"""The decision-maker: the design core (:mod:`controller.design`), the policy, its core and service.

- :mod:`controller.design`: Lemma 1's Riccati equation and gain, the second-moment operator, the
  dropout limit ``p_max``, Theorem 3's robust test, the sampling-period bounds, and the one
  :class:`controller.design.loop_design.LoopDesign` every command and service takes its loop from.
- :mod:`controller.policy`: the sans-IO predictor policy ``u_k = K xhat_{k+d|k-1}`` (eqs. (8)-(9)).
- :mod:`controller.core`: the sans-IO controller: which samples are answered, and the command's
  ``m`` copies, as effects for a driver to carry out.
- :mod:`controller.service`: the core on Zenoh, replicating ``u_k`` over the ``m`` flows.

Imports only the ground (:mod:`sdnloop` below :mod:`sdnloop.check`, :mod:`sdnloop.offline`,
:mod:`sdnloop.live` and :mod:`sdnloop.app`).
"""
