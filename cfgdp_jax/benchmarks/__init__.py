"""Benchmarks (`cfgdp bench`, `make bench`): timing.py (warm-up, repeats, machine facts),
suite.py (the measurements), report.py (JSON, markdown, the README table), bench.py (the CLI)."""
