"""Experiments: ``python -m experiments.<domain>``, run from a clone (not installed).

Design notes: docs/design_notes/experiments.md#experiments__init__py
"""
