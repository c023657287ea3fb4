"""Benchmarks and validation runs (``voxcol bench ...``, ``voxcol validate ...``).

They are built on the public scene API a user has (``voxcol.load_scene`` with
overrides, the World it builds, the Simulator's public attributes); nothing in the
core imports this package.
"""
