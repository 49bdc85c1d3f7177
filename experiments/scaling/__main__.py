"""``python -m experiments.scaling``."""


from experiments import shutdown
from experiments.scaling.driver import main

if __name__ == "__main__":  # not in the batch phases' spawned processes (``__mp_main__``)
    shutdown.run_cli(main)
