"""Benchmarks: ``python -m bench.bench_<topic>``; ``python -m bench.run_all`` runs them all.

Each is a program, as the command line is: one BLAS thread, set before any benchmark imports numpy
(importing the library itself sets nothing).
"""

from sdnloop.app.cli import one_blas_thread

one_blas_thread()
