"""Experiments: each one command that runs many trainings and writes ``results.json`` and ``report.md``.

``EXPERIMENTS`` maps a name to a one-line description; ``po4ao experiment --list`` prints it.
"""

EXPERIMENTS = {
    "robustness": "PO4AO vs the per-condition tuned integrator over winds, r0 and magnitudes (one factor at a time)",
}
