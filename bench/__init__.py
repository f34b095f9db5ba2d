"""Benchmarks: each `bench_<name>.py` defines `run(quick: bool = False) -> dict[str, float]`."""
