"""Torch side of evtool: models, simulator, training, attacks, evaluation and the CLI.

Importing this package imports no torch: heavy modules are imported by the commands that
need them (DESIGN §2).
"""
