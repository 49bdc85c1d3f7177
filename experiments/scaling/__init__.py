"""How DPT's transfer grows with the training batch: scores against the number of training
instances N (``python -m experiments.scaling``; see :mod:`experiments.scaling.study` for the
flags). Modules: ``study`` (settings and CLI), ``batches`` (the batch phases, one process each),
``evaluation`` (the points on the shared panel), ``summary`` (scores over the study), ``report``
(scaling.md, the figure, the console) and ``driver`` (all of it in order, and ``main``).
"""
