"""Benchmarks behind ``voxcol bench``: they print their numbers; nothing here is imported by the simulator."""
