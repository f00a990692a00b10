"""The live tools: a run's records served to Foxglove as they happen, and a log played back on Zenoh.

- :mod:`~sdnloop.live.live_view`: the live view (the ``/live/*`` series derived from the records,
  and the Foxglove server), which ``record``, ``demo`` and ``replay`` serve under ``--foxglove``;
  :mod:`~sdnloop.live.live_flag` is that flag, light enough for every parser;
- :mod:`~sdnloop.live.replay`: ``sdnloop replay LOG``, the records published again on their keys at
  their pace; :mod:`~sdnloop.live.playback` its pace as a rule under any clock,
  :mod:`~sdnloop.live.replay_control` its commands (a Zenoh query or a key press) and
  :mod:`~sdnloop.live.terminal_keys` the key presses.

They read what the offline tools read (the log contract, :mod:`sdnloop.check`'s interval) and sit
beside them, under the application.
"""
