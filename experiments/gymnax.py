"""DPT vs HiP-MDP vs PCA on a family the project does not ship: any gymnax environment whose
``EnvParams`` float fields are the hidden parameters (issue 22).

    python -m experiments.gymnax --env CartPole-v1 --vary length=0.3,masspole=0.3 [...]

Design notes: docs/design_notes/experiments.md#experimentsgymnaxpy
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

from dpt_jax.learn.ddqn import DDQNConfig
from dpt_jax.transfer.config import OracleConfig
from dpt_jax.transfer.domain import Domain
from dpt_jax.transfer.families import (
    FAMILY_PANEL_SEED,
    FAMILY_TEST_SEED,
    make_domain,
)
from experiments import acrobot, cli, machine, runner, shutdown
from experiments.cli import CLIError
from experiments.instances import parse_instances
from experiments.runner import ExperimentSpec

PROG = "python -m experiments.gymnax"
NUM_TRAIN = 8
"""Default training instances: the family's first 8 presets."""
NUM_TEST = 3
"""Default test instances: prior draws with ``FAMILY_TEST_SEED``."""
PANEL_SIZE, QUICK_PANEL_SIZE = 10, 2
"""The reported panel's size (prior draws with ``FAMILY_PANEL_SEED``), and with ``--quick``."""

# One rule for small classic-control envs (a few observations and actions, episodes of up to a
# few hundred steps): CleanRL's DQN for CartPole and Acrobot, set on a family that is not
# reported (CartPole varying gravity and force_mag; docs/studies/gymnax_budget_in_transitions.md):
# 500,000 transitions per expert and oracle, ε linear to 0.05 over the first half, a
# 10,000-transition buffer, (120, 84) Q-networks, Adam 2.5e-4 on minibatches of 128, one update
# every 10 steps from 10,000, a hard target copy every 50 updates (500 steps), squared TD error;
# the best chunk's greedy network kept (5 scoring episodes). Our paper-domain DDQN (soft target)
# at 100,000 transitions had 1 of 8 tuning experts >= 450, this rule 7 (the eighth 439).
EXPERT_DDQN = DDQNConfig(
    hidden=(120, 84), learning_rate=2.5e-4, batch_size=128, updates_per_block=1, train_every=10,
    learning_starts=10_000, target_every=50, buffer_capacity=10_000, loss="mse",
    max_grad_norm=10.0, num_steps=500_000, eps_min=0.05,
)
# HiP-MDP's plans keep 3 simulated episodes of the paper domains' DDQN (its cost, stated up front).
HIPMDP_DDQN = DDQNConfig(hidden=(64, 64), num_episodes=3, eps_decay=0.98, buffer_capacity=30_000)


# The oracle fine-tunes the training expert that does best on the test instance (scored first, so
# it is never worse) for a fifth of an expert's budget, as the paper domains' oracles start from
# an expert: a fresh 500,000-transition DDQN per test instance took 2 min 38 s of the CartPole
# run's 11 min 29 s (docs/studies/cartpole_cleanrl_rule.md).
ORACLE = OracleConfig(starts=("expert",), steps=100_000, snapshot_episodes=5)

# The test phase adapts after every one of the first 20 transitions, and w_b snaps to the
# best-fitting training latent (pi is trained only there) instead of 100 Adam steps away from it.
# Chosen on the validation panels (test seed 777) of both CartPole families, seeds 0-2: DPT 0.662
# -> 0.999 and, with the wiring hidden, 0.03 -> 0.90 (docs/results.md#snapping-the-latent). HiP-MDP
# keeps its 21 plans. PCA keeps its re-projection every 20 transitions, 20 times: from the first 20
# transitions alone it fell to 0.00 on gymnax Acrobot's validation panel, against 0.44
# (docs/results.md#pcas-own-schedule).
TEST_PHASE = {
    "eval.update_every": 1, "eval.max_updates": 20, "eval.infer_steps": 0,
    "eval.pca_update_every": 20, "eval.pca_max_updates": 20,
}

CONFIG = acrobot.CONFIG.replace(
    **{"batch.ddqn": EXPERT_DDQN, "batch.expert_snapshot_episodes": 5,
       "eval.hipmdp_ddqn": HIPMDP_DDQN, "oracle": ORACLE, **TEST_PHASE}
)
"""A small classic-control gymnax family's default budgets (``--quick``: ``CONFIG.quick()``)."""



def add_family_arguments(p: argparse.ArgumentParser) -> None:
    """``--env``, ``--vary`` and ``--num-train`` (also shown in the runner's --help)."""
    g = p.add_argument_group("the family")
    g.add_argument("--env", default=None, help="a gymnax env id, e.g. CartPole-v1 (required)")
    g.add_argument(
        "--vary",
        default=None,
        help="hidden parameters as FIELD=STD,...: EnvParams float fields and the std of their "
        "multiplicative prior, e.g. length=0.3,masspole=0.3 (required)",
    )
    g.add_argument(
        "--flip",
        default=None,
        help="varied fields whose sign is hidden too, FIELD,...: each instance negates them with "
        "probability 1/2 (e.g. force_mag: the best action then depends on the instance)",
    )
    g.add_argument(
        "--num-train",
        type=int,
        default=NUM_TRAIN,
        help=f"training instances: the family's first N presets (default {NUM_TRAIN})",
    )


def parse_vary(text: str) -> dict[str, float]:
    """``"length=0.3,masspole=0.3"`` as ``{"length": 0.3, "masspole": 0.3}``, or a CLIError."""
    out: dict[str, float] = {}
    pairs = [part.strip() for part in text.split(",") if part.strip()]
    if not pairs:
        raise CLIError("--vary: expected FIELD=STD[,FIELD=STD...], e.g. length=0.3,masspole=0.3")
    for pair in pairs:
        field, sep, std = (s.strip() for s in pair.partition("="))
        if not sep or not field:
            raise CLIError(f"--vary: expected FIELD=STD, got {pair!r}")
        try:
            value = float(std)
        except ValueError:
            raise CLIError(f"--vary: the std of {field!r} must be a number, got {std!r}") from None
        if field in out:
            raise CLIError(f"--vary: {field!r} given twice")
        out[field] = value
    return out


def make_spec(
    env_id: str, vary: dict[str, float], num_train: int = NUM_TRAIN, flip: tuple[str, ...] = ()
) -> ExperimentSpec:
    """The runner's spec for the gymnax family ``env_id`` varying ``vary`` (the signs of ``flip``
    hidden too); raises CLIError."""
    try:
        from dpt_jax.envs.gymnax_adapter import NUM_PRESETS, gymnax_family
    except ImportError as err:
        raise CLIError(str(err)) from None
    import gymnax

    if env_id not in gymnax.registered_envs:
        raise CLIError(f"--env: unknown gymnax env {env_id!r}; registered: "
                       f"{sorted(gymnax.registered_envs)}")
    pca = CONFIG.batch.pca_components
    if num_train < pca:
        raise CLIError(f"--num-train must be >= {pca} (the PCA baseline's components), "
                       f"got {num_train}")
    where = f"--env {env_id} --vary {','.join(f'{k}={v:g}' for k, v in vary.items())}"
    if flip:
        where += f" --flip {','.join(flip)}"
    try:
        env = gymnax_family(env_id, vary, presets=max(num_train, NUM_PRESETS), flip=flip)
    except ValueError as err:
        raise CLIError(f"{where}: {err}") from None

    def build_domain(
        num_test: int | None, instances: list[dict] | None, test_seed: int | None = None
    ) -> Domain:
        """The first ``num_train`` presets; ``NUM_TEST`` (or ``num_test``) draws, or given."""
        if instances is not None:
            from dpt_jax.envs.core import stack_trees

            test = stack_trees([env.perturb(e["perturbation"]) for e in instances])
            names = [e["name"] for e in instances]
        else:
            n = NUM_TEST if num_test is None else num_test
            test, names = n, [f"new_{env_id}_{i}" for i in range(n)]
        seed = FAMILY_TEST_SEED if test_seed is None else test_seed
        return make_domain(env, num_train, test, test_names=names, test_seed=seed)

    try:
        build_domain(None, None)  # every check before any training: e.g. a missing model reward
    except ValueError as err:
        raise CLIError(f"{where}: {err}") from None
    stds = ", ".join(f"{k} (std {v:g}{', sign hidden' if k in flip else ''})"
                     for k, v in env.vary.items())  # fmt: skip
    return ExperimentSpec(
        name=env.name,
        build_domain=build_domain,
        config=CONFIG,
        paper={"unit_note": (
            f"Family: gymnax {env_id}, hidden parameters {stds}, each nominal x (1 + delta), "
            f"delta ~ N(0, std^2)"
            + (", signs hidden, negated with probability 1/2 (presets alternate)" if flip else "")
            + f"; trained on its first {num_train} presets. Not in the paper."
        )},
        parse_instances=lambda doc: parse_instances(doc, "gymnax", perturb=env.perturb),
        **_cli_fields(),
    )


def _cli_fields() -> dict[str, Any]:
    """The spec's fields that need no family (all --help shows)."""
    return {
        "panel_size": PANEL_SIZE,
        "quick_panel_size": QUICK_PANEL_SIZE,
        "panel_seed": FAMILY_PANEL_SEED,
        "prog": PROG,
        "description": "DPT vs HiP-MDP vs PCA on a gymnax environment family: the EnvParams "
        "fields named in --vary are the hidden parameters.",
        "add_arguments": add_family_arguments,
        "module": "experiments.gymnax",
    }


def _help_only(*args: Any, **kwargs: Any) -> Any:
    raise RuntimeError("a --help spec builds no domain")


def spec_from_argv(argv: list[str]) -> ExperimentSpec:
    """Read the family's flags from ``argv`` (the rest is the runner's) and build its spec."""
    pre = cli.Parser(prog=PROG, add_help=False, allow_abbrev=False)
    add_family_arguments(pre)
    args, rest = pre.parse_known_args(argv)
    if {"-h", "--help"} & set(rest):  # --help needs no family: the runner prints it and exits
        return ExperimentSpec(
            name=f"gymnax-{args.env or 'ENV'}", build_domain=_help_only, config=CONFIG,
            paper={}, **_cli_fields(),
        )
    if args.env is None or args.vary is None:
        raise CLIError("--env and --vary are required, e.g. --env CartPole-v1 "
                       "--vary length=0.3,masspole=0.3")
    flip = tuple(f.strip() for f in (args.flip or "").split(",") if f.strip())
    return make_spec(args.env, parse_vary(args.vary), args.num_train, flip)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point: the family's flags, then :func:`experiments.runner.main`."""
    argv = sys.argv[1:] if argv is None else list(argv)
    # the compilation cache before building the family compiles anything (JAX looks once)
    machine.use_compile_cache(machine.compile_cache_dir(os.environ, "--no-compile-cache" in argv))
    return cli.exit_status(lambda: runner.run_experiment(spec_from_argv(argv), argv))


if __name__ == "__main__":
    shutdown.run_cli(main)
