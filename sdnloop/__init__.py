"""sdnloop: networked control loops over multi-path networks, on Zenoh.

The packages beside this one hold the three parts of the loop the paper describes
(Tan, Wong, Zhang, "Integrated Stabilization Policy over a Software Defined Network"):
``controller`` (design and the decision-maker), ``pathsim`` (the flows and their delays) and
``actuator`` (the application-time deadline). This package is both the ground they stand on and
the application on top of them; each layer imports only the layers below (``lint-imports``):

- :mod:`sdnloop.app`: the command line, its commands, the demo, the plant and recorder services;
- :mod:`sdnloop.offline`: the tools that read and judge logs (check, plot, simulate, sweep, ...);
- ``controller``, ``pathsim``, ``actuator``: the three roles, independent of each other;
- the ground: :mod:`sdnloop.service` (the lifecycle every service shares), :mod:`sdnloop.session`,
  :mod:`sdnloop.log` (the MCAP contract), :mod:`sdnloop.wire` (every key and packet),
  :mod:`sdnloop.scenario`, and below them the clock, the delay laws, exact sampling, the plant,
  matrices and the errors.
"""

__version__ = "0.1.0"

import os as _os

# The numerics are small dense matrices, for which a multi-threaded BLAS is ~100x slower (thread
# wake-ups per call). Importing the package (the CLI and every service do) sets one thread unless
# the user chose otherwise; it must happen before numpy is first imported.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
