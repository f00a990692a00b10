"""sdnloop: networked control loops over multi-path networks, on Zenoh.

The packages beside this one hold the three parts of the loop the paper describes
(Tan, Wong, Zhang, "Integrated Stabilization Policy over a Software Defined Network"):
``controller`` (design and the decision-maker), ``pathsim`` (the flows and their delays) and
``actuator`` (the application-time deadline). This package is both the ground they stand on and
the application on top of them; each layer imports only the layers below (``lint-imports``):

- :mod:`sdnloop.app`: the command line, its commands, the demo, the plant and recorder services;
- :mod:`sdnloop.offline`: the tools that read or make logs (plot, simulate, resim, sweep, info), and
  beside them :mod:`sdnloop.live` (the live view and ``replay``);
- :mod:`sdnloop.check`: the checks that judge a log, one module per rule group;
- ``controller``, ``pathsim``, ``actuator``: the three roles, independent of each other;
- the ground: :mod:`sdnloop.service` (the lifecycle every service shares), :mod:`sdnloop.session`,
  :mod:`sdnloop.log` (the MCAP contract), :mod:`sdnloop.wire` (every key and packet),
  :mod:`sdnloop.scenario`, and below them the clock, the delay laws, exact sampling, the plant,
  matrices and the errors.

Importing the package changes nothing in the process (no environment variable, no thread setting):
the command line alone (:func:`sdnloop.app.cli.main`, which every service it starts also runs)
asks for one BLAS thread.
"""

__version__ = "0.1.0"
