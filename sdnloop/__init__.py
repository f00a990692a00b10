"""sdnloop: networked control loops over multi-path networks, on Zenoh.

The packages beside this one hold the three parts of the loop the paper describes
(Tan, Wong, Zhang, "Integrated Stabilization Policy over a Software Defined Network"):
``controller`` (design and the decision-maker), ``pathsim`` (the flows and their delays) and
``actuator`` (the application-time deadline). This package holds what they share: the scenario
model, the wire packets, the MCAP log contract, the plant, the command line and the offline tools.
"""

__version__ = "0.1.0"

import os as _os

# The numerics are small dense matrices, for which a multi-threaded BLAS is ~100x slower (thread
# wake-ups per call). Importing the package (the CLI and every service do) sets one thread unless
# the user chose otherwise; it must happen before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
