"""Experiments: each one command that runs many trainings and writes ``results.json`` and ``report.md``.

:mod:`.catalog` names them (``EXPERIMENTS``, what ``po4ao experiment --list`` prints) and runs one
(:func:`~.catalog.run_experiment`); :mod:`.registry` names the controllers a comparison runs. Nothing is imported
here, so that a command that only names them (the CLI's parsers) loads no experiment, and no torch.
"""
