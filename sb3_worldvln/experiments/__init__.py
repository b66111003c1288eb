"""Experiments over the library: the method comparison (``sb3-worldvln compare``) and the end-to-end
demo built on it (``sb3-worldvln demo``). Benchmarks sit beside them, in :mod:`sb3_worldvln.bench`.
"""
