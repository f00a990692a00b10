"""The design core and the decision-maker.

Design numerics (the paper's Section III): exact sampling (:mod:`controller.discretize`), Lemma 1's
delay-dependent Riccati equation, gain and predictor (:mod:`controller.riccati`), its independent
check on the augmented state (:mod:`controller.augmented`), the maximum dropout rate of Lemma 2 /
Theorems 1 and 4 (:mod:`controller.dropout_limit`), Theorem 3's robust test (:mod:`controller.robust`)
and the whole design step (:mod:`controller.design`, CLI in :mod:`controller.design_cli`).
Sampling-period bounds and the decision-maker's policy and service live beside them.
"""
