"""Benchmarks of sb3_pnf: ``python benchmarks/run.py --out results.json`` (see ``BENCHMARKS.md``)."""
