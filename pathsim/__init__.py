"""pathsim: the m flows of the paper's SDN (Section II), each delaying copy i of u_k by d_k^i ~ F_i.

- the delay laws F_i themselves, their spec language (``exp:rate=0.5``) and the dropout
  probability ``p = prod_i (1 - F_i(d h))`` are part of the scenario: :mod:`sdnloop.distributions`;
- :mod:`pathsim.shaper_core`: every rule for a copy (refused, unparsed, repeated, a ``k`` not sent
  yet, lost, due now or held, what is recorded), sans-IO, over the shapers;
- :mod:`pathsim.shaper`: the sans-IO per-flow shaper (independent delays, overtaking allowed);
- :mod:`pathsim.draws`: the seeded delay draws per flow (and draws replayed from a log);
- :mod:`pathsim.service`: the shapers on Zenoh, one per flow;
- :mod:`pathsim.netns`, :mod:`pathsim.udp_probe`, :mod:`pathsim.netem`: kernel-level flows for lab
  machines: a veth pair per flow between two namespaces, delayed by ``tc netem``.
"""
