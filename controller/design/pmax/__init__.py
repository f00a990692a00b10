"""The maximum tolerable dropout rate ``p_max`` (Lemma 2, Theorems 1 and 4), one module per method.

- :mod:`.closed_form`: Theorem 1 (scalar) and Theorem 4 (decoupled plants);
- :mod:`.riccati_oracle`: Lemma 1's Riccati on the unstable modes, the "yes" certificate;
- :mod:`.boundary`: Newton on the boundary ``T_p(X) = X`` and Collatz-Wielandt "no" certificates;
- :mod:`.limit`: :func:`p_max`, the fast path with bisection as the fallback;
- :mod:`.certified`: :func:`certified_test`, ``p < p_max`` decided for one ``p`` with a certificate.
"""

from controller.design.pmax.certified import (
           StabilityTest,
           TestHint,
           certified_test,
           collatz_wielandt_lower_bound,
)
from controller.design.pmax.closed_form import p_max_decoupled, p_max_scalar
from controller.design.pmax.limit import PmaxResult, p_max
from controller.design.pmax.riccati_oracle import stabilizable, unstable_part

__all__ = ["PmaxResult", "StabilityTest", "TestHint", "certified_test", "collatz_wielandt_lower_bound",
           "p_max", "p_max_decoupled", "p_max_scalar", "stabilizable", "unstable_part"]
