"""How DPT's transfer grows with the training batch: scores against the number of training
instances N (``python -m experiments.scaling``; see :mod:`experiments.scaling.study` for the flags).

Design notes: docs/design_notes/experiments.md#experimentsscaling__init__py
"""
