"""Wall-clock of DPT vs HiP-MDP vs PCA on a new instance's first episode, and DPT/PCA scaling.

    python -m benchmarks.dpt_vs_hipmdp [--quick] [--domains hiv,acrobot,navigation] [...]

Design notes: docs/design_notes/benchmarks.md#benchmarksdpt_vs_hipmdp__init__py
"""

from benchmarks.dpt_vs_hipmdp.report import PAPER, TARGETS

__all__ = ["PAPER", "TARGETS"]
