"""Torch side of evtool: models, simulator, training (:mod:`toolkit.train`), privacy audits
(:mod:`toolkit.audit`), evaluation (:mod:`toolkit.eval`), the demo, its report and the CLI.

Importing this package imports no torch: heavy modules are imported by the commands that
need them (DESIGN §2). ``toolkit`` may import ``runtime``; ``runtime`` never imports ``toolkit``.
"""
