"""Wall-clock of DPT vs HiP-MDP vs PCA on a new instance's first episode, and DPT/PCA scaling.

    python -m benchmarks.dpt_vs_hipmdp [--quick] [--domains hiv,acrobot,navigation]
                                       [--repeats N] [--hipmdp-repeats N] [--out FILE]
                                       [--seed N] [--hipmdp-episodes N] [--scaling 1,10,100]
                                       [--artifacts-root DIR] [--train-full]

What is timed, per domain, with the trained artifacts of ``python -m experiments.<domain>``
(``ROOT/<domain>/artifacts``, ``ROOT/<domain>-quick/artifacts`` for the quick budgets: the
experiments' default ``--out``; keys ``stage_keys(--seed).batch``, so either reuses the other's):

- ``DPT_s``, ``HiP-MDP_s``, ``PCA_s``: one jitted first episode on the domain's first test
  instance (the methods of :mod:`dpt_jax.transfer.methods`, the domain's update schedule), the
  median over ``--repeats`` keys of the run time after compilation; ``compile_s`` apart
  (``lower(...).compile()``). Every episode and piece takes the artifacts as an argument.
- ``breakdown``: the same pieces jitted and timed on their own, with the same artifacts, each
  round-robin with its method's whole episode (call ``i`` of every piece and of the episode
  before call ``i + 1`` of any), so that a change in the machine's load falls on the pieces and
  the whole alike.
  DPT: ``latent_inference_s`` (the schedule's ``num_updates`` calls of ``methods.refit_latent``,
  the episode's own re-fit, warm started, on the first ``num_updates x update_every``
  transitions: the episode's buffer, which is sized to what the schedule can fill),
  ``acting_s`` (``pi(s, w)`` with epsilon-greedy on each of the episode's ``max_steps``
  observations, sequentially) and ``environment_s`` (the real environment stepped through the
  same actions).
  HiP-MDP: one plan (``num_plans = num_updates + 1``: before the first action and after every
  update) is ``trainer.train_episodes`` on the BNN model for the simulated-episode count. Its
  pieces: ``bnn_rollouts`` (the same number of simulated episodes with the same epsilon-greedy
  Q-network acting but no learning: BNN predictions, model rewards and Q forward passes) and
  ``ddqn_updates`` (the plan's minibatch updates alone, ``episodes x ceil(T / train_every) x
  updates_per_block`` of them, on a buffer the plan filled; the trainer computes every block's
  updates, masked when inactive, so this count is exact). The episode's pieces are
  ``planning_s`` (one plan times ``num_plans``) and the same latent inference as DPT.
  Pieces timed alone need not add up to the whole they belong to (outside it they lose its
  fusion and run at other moments), so nothing is derived by subtraction unless it is
  non-negative: each whole records ``parts_sum_s`` (the sum of its pieces), ``parts_over_total``
  (that sum over the whole) and ``rest_s`` (the whole minus the sum: scan bookkeeping, buffer
  writes, and for HiP-MDP acting and the environment), None where the pieces took longer than
  the whole; the plan likewise (``plan_parts_sum_s``, ``plan_parts_over_total``,
  ``plan_rest_s``: buffer writes and the masking of inactive updates).
- ``scaling``: ``methods.vmapped(episode)`` of DPT and PCA over 1, 10 and 100 new instances
  (1 and 10 with ``--quick``) drawn with ``env.sample_params`` (seeded), total and per instance.

Every figure is the median of ``--repeats`` calls of one compiled executable (``--hipmdp-repeats``
for HiP-MDP, whose default-run episode takes minutes); the first call after compiling is often
slower, so use at least 3 repeats for numbers you report. The JSON records the machine and its
load averages: on a shared machine, other processes inflate the numbers.

Without ``--quick``, the HiP-MDP baseline plans with the original's 500 simulated episodes; with
it, the quick configuration's count. Artifacts: ``--quick`` uses (training if absent) the quick
budgets; otherwise the default budgets' artifacts when all four stages exist, else the quick
budgets' (trained if absent, said so in the output; ``--train-full`` trains the default budgets
instead). Test-phase settings always come from the selected configuration (default or quick), the
batch settings from the artifacts'.

Modules: :mod:`.artifacts` (domain, artifacts, configuration), :mod:`.pieces` (the pieces as
functions), :mod:`.measure` (the timings), :mod:`.report` (targets and table), ``__main__``
(the command line).
"""

from benchmarks.dpt_vs_hipmdp.report import PAPER, TARGETS

__all__ = ["PAPER", "TARGETS"]
