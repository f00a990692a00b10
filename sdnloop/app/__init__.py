"""The application: the ``sdnloop`` command line, its commands and the services it launches.

The top layer: it may import everything below (:mod:`sdnloop.offline`, :mod:`sdnloop.live`,
:mod:`sdnloop.check`, the three role packages ``controller``, ``pathsim``, ``actuator``, and the
ground), and nothing imports it.
"""
