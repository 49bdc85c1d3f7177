"""Experiments: ``python -m experiments.<domain>``, run from a clone (not installed).

Importing them touches no JAX device, so each command starts JAX's distributed runtime from its
``--coordinator/--num-processes/--process-id`` flags (or the environment JAX reads) first thing.
"""
