"""Experiments: ``python -m experiments.<domain>``.

Run as ``python -m experiments.X``, this package starts JAX's distributed runtime from
``--coordinator/--num-processes/--process-id`` (or the environment JAX reads) before the domain
modules import anything that touches a JAX device.
"""

import sys as _sys

if _sys.argv[:1] == ["-m"]:
    from dpt_jax.distributed import initialize_from_argv as _initialize_from_argv

    try:
        _initialize_from_argv(_sys.argv[1:])
    except (ValueError, RuntimeError):
        pass  # the runner repeats the call and reports the error as a one-line CLI error
