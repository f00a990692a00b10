"""Benchmarks: ``python -m bench.bench_<topic>``; ``python -m bench.run_all`` runs them all."""
