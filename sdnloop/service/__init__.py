"""What every live service shares: its configuration, the run's ``t0``, its log stream, stopping,
and the one lifecycle (:mod:`.lifecycle`) the five services run in."""
