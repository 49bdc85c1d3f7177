"""``python -m experiments.scaling``."""

import sys

from experiments.scaling.driver import main

if __name__ == "__main__":  # not in the batch phases' spawned processes (``__mp_main__``)
    sys.exit(main())
