"""The ``sb3-worldvln`` sub-commands (the top layer): each module exposes ``add_arguments(parser)``
and ``run(args) -> int`` for :mod:`sb3_worldvln.cli`, and nothing in the library imports them.

``demo``, ``compare`` and ``bench`` live in :mod:`sb3_worldvln.experiments` and
:mod:`sb3_worldvln.bench`; ``sim-vehicle`` in :mod:`sb3_worldvln.envs.mavlink.sim_cli`.
"""
