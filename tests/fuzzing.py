"""How many examples the property-based (hypothesis) fuzz tests draw: a settings profile per size.

``SDNLOOP_FUZZ`` picks the profile; unset, it is ``short``, the run of ``make test``:

- ``short``: 150 examples a test (60 where each example writes and reads a log file), a few seconds
  in all; it catches a decoder or parser that raises a foreign exception on a common input.
- ``long``: 100 000 examples a test (40 000 with files), for the rarer inputs; ``make fuzz`` runs
  it, a nightly job rather than a developer's.

Every profile is derandomized (the examples follow from the test alone, no example database), so a
failure reproduces by running the same test again under the same profile.
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

#: Examples a test draws, and examples a test that writes a file per example draws, by profile.
SIZES = {"short": (150, 60), "long": (100_000, 40_000)}

for _name, (_examples, _) in SIZES.items():
    settings.register_profile(f"sdnloop-{_name}", max_examples=_examples, deadline=None, derandomize=True,
                              database=None,
                              suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

PROFILE = os.environ.get("SDNLOOP_FUZZ", "short")
if PROFILE not in SIZES:
    raise ValueError(f"SDNLOOP_FUZZ={PROFILE!r}: expected one of {', '.join(SIZES)}")

#: The settings of a fuzz test under the chosen profile.
FUZZ = settings(settings.get_profile(f"sdnloop-{PROFILE}"))
#: The same for a test that writes and reads a file per example.
FUZZ_FILES = settings(FUZZ, max_examples=SIZES[PROFILE][1])
