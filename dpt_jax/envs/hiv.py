"""The HIV treatment HiP-MDP family (Adams et al. 2004, Ernst et al. 2006; HiP-MDP patients).

Design notes: docs/design_notes/envs.md#dpt_jaxenvshivpy
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from dpt_jax.envs.core import Environment
from dpt_jax.envs.integrate import etdrk4_compensated, rk4_compensated
from dpt_jax.envs.presets import load_presets
from dpt_jax.validation import as_numbers, check_choice, check_positive_fields, perturbed_fields

DECISION_DAYS = 5.0
"""Days per decision."""
NUM_SUBSTEPS = 150
"""Exponential RK4 steps per decision (h = 1/30 day); see the module's design notes."""
RK4_SUBSTEPS = 1000
"""Classical RK4 steps per decision of :func:`integrate_rk4` (h = 0.005 day)."""
INTEGRATORS = ("etdrk4", "rk4")
"""Names accepted by ``HIV(integrator=...)``."""
PRIOR_STD = 0.25
"""Standard deviation of the fractional perturbations drawn by :meth:`HIV.sample_params`."""
MIN_DELTA = -0.9
"""Positivity guard: sampled perturbations are clipped below at this value."""
MAX_F = 1.0
"""Upper bound of the efficacy ratio ``f`` (a fraction)."""

PARAM_NAMES = (
    "lambda1", "d1", "k1", "lambda2", "d2", "f", "k2", "delta", "m1", "m2",
    "NT", "c", "rho1", "rho2", "lambdaE", "bE", "Kb", "dE", "Kd", "deltaE",
)  # fmt: skip
VARIED = ("lambda1", "lambda2", "k1", "k2", "f", "m1", "m2", "lambdaE", "bE", "Kb", "dE", "Kd")
"""The constants that differ between patients (the family's hidden parameters)."""

UNHEALTHY = np.asarray([163573.0, 5.0, 11945.0, 46.0, 63919.0, 24.0], dtype=np.float32)
"""The unhealthy steady state (start of every episode). Constants are numpy: importing the
package touches no device (JAX's distributed runtime must start first)."""
HEALTHY = np.asarray([967839.0, 621.0, 76.0, 6.0, 415.0, 353108.0], dtype=np.float32)
"""The healthy steady state."""
ACTIONS = np.asarray([[0.0, 0.0], [0.7, 0.0], [0.0, 0.3], [0.7, 0.3]], dtype=np.float32)
"""``(eps1, eps2)`` of each action, Ernst's order."""


@struct.dataclass
class HIVParams:
    """The 20 constants of one patient (Adams 2004 baseline by default); leaves may be batched."""

    lambda1: Any = 1e4
    """Production rate of type-1 target cells T1 [cells/ml/day], > 0."""
    d1: Any = 0.01
    """Death rate of T1 [1/day], > 0."""
    k1: Any = 8e-7
    """Infection rate of T1 [ml/virion/day], > 0."""
    lambda2: Any = 31.98
    """Production rate of type-2 target cells T2 [cells/ml/day], > 0."""
    d2: Any = 0.01
    """Death rate of T2 [1/day], > 0."""
    f: Any = 0.34
    """RTI efficacy reduction in T2 (T2 sees f * eps1), in (0, 1]."""
    k2: Any = 1e-4
    """Infection rate of T2 [ml/virion/day], > 0."""
    delta: Any = 0.7
    """Death rate of infected cells [1/day], > 0."""
    m1: Any = 1e-5
    """Immune clearance rate of T1* [ml/cell/day], > 0."""
    m2: Any = 1e-5
    """Immune clearance rate of T2* [ml/cell/day], > 0."""
    NT: Any = 100.0
    """Virions produced per infected cell [virions/cell], > 0."""
    c: Any = 13.0
    """Virus clearance rate [1/day], > 0."""
    rho1: Any = 1.0
    """Virions infecting a T1 cell [virions/cell], > 0."""
    rho2: Any = 1.0
    """Virions infecting a T2 cell [virions/cell], > 0."""
    lambdaE: Any = 1.0
    """Production rate of immune effectors E [cells/ml/day], > 0."""
    bE: Any = 0.3
    """Maximum birth rate of E [1/day], > 0."""
    Kb: Any = 100.0
    """Saturation constant of E birth [cells/ml], > 0."""
    dE: Any = 0.25
    """Maximum death rate of E [1/day], > 0."""
    Kd: Any = 500.0
    """Saturation constant of E death [cells/ml], > 0."""
    deltaE: Any = 0.1
    """Natural death rate of E [1/day], > 0."""

    def __post_init__(self) -> None:
        check_positive_fields(self, PARAM_NAMES)
        f = as_numbers(self.f)
        if f is not None and np.any(f > MAX_F):
            raise ValueError(f"f must be in (0, 1], got {self.f!r}")

    def perturb(self, deltas: Mapping[str, float]) -> HIVParams:
        """A copy with each named constant multiplied by ``1 + delta`` (any of the 20 names)."""
        return self.replace(**perturbed_fields(self, PARAM_NAMES, deltas))


@struct.dataclass
class HIVState:
    """Environment state: the raw 6-vector and the decision counter."""

    x: jax.Array
    """Raw state (T1, T2, T1*, T2*, V, E) [cells or virions per ml] (float32)."""
    time: jax.Array
    """Decisions taken so far in the episode (int32)."""


def _rates(params: HIVParams, eps1: jax.Array, eps2: jax.Array) -> dict[str, jax.Array]:
    """Coefficients that stay constant over a decision (hoisted out of the RK4 loop)."""
    p = jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), params)
    a1 = (1.0 - eps1) * p.k1
    a2 = (1.0 - p.f * eps1) * p.k2
    return {
        "a1": a1,
        "a2": a2,
        "b1": p.rho1 * a1,
        "b2": p.rho2 * a2,
        "prod": (1.0 - eps2) * p.NT * p.delta,
        "p": p,
    }


def _rhs(r: dict[str, Any], y: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
    """The right-hand side on a tuple of the six components, given :func:`_rates`."""
    p = r["p"]
    t1, t2, t1s, t2s, v, e = y
    inf1 = r["a1"] * v * t1
    inf2 = r["a2"] * v * t2
    i = t1s + t2s
    # bE I/(I+Kb) - dE I/(I+Kd) with one division
    e_net = (p.bE * (i + p.Kd) - p.dE * (i + p.Kb)) * i / ((i + p.Kb) * (i + p.Kd))
    return (
        p.lambda1 - p.d1 * t1 - inf1,
        p.lambda2 - p.d2 * t2 - inf2,
        inf1 - (p.delta + p.m1 * e) * t1s,
        inf2 - (p.delta + p.m2 * e) * t2s,
        r["prod"] * i - (p.c + r["b1"] * t1 + r["b2"] * t2) * v,
        p.lambdaE + (e_net - p.deltaE) * e,
    )


def derivatives(params: HIVParams, x: jax.Array, eps1: jax.Array, eps2: jax.Array) -> jax.Array:
    """``dx/dt`` of the raw state ``x`` (6,) under drug efficacies ``eps1`` (RTI), ``eps2`` (PI)."""
    x = jnp.asarray(x, jnp.float32)
    rates = _rates(params, jnp.asarray(eps1, jnp.float32), jnp.asarray(eps2, jnp.float32))
    return jnp.stack(_rhs(rates, tuple(x[..., i] for i in range(6))), axis=-1)


def _t2_loss(r: dict[str, Any], y: tuple[jax.Array, ...]) -> dict[int, jax.Array]:
    """The stiff mode, as a diagonal linear coefficient: T2's loss rate ``-(d2 + a2 V)``."""
    return {1: -(r["p"].d2 + r["a2"] * y[4])}


def _one_decision(params: HIVParams, x: jax.Array, action: jax.Array, solve) -> jax.Array:
    """``solve(rates, y0)`` over one decision, on the tuple of the six components of ``x``."""
    eps = jnp.asarray(ACTIONS)[action]
    rates = _rates(params, eps[0], eps[1])
    x = jnp.asarray(x, jnp.float32)
    return jnp.stack(solve(rates, tuple(x[i] for i in range(6))))


@jax.jit
def integrate(params: HIVParams, x: jax.Array, action: jax.Array) -> jax.Array:
    """Raw state after one 5-day decision under ``action`` (0-3) from ``x`` (exponential RK4)."""

    def solve(rates, y0):
        return etdrk4_compensated(
            lambda y: _rhs(rates, y), lambda y: _t2_loss(rates, y), y0, DECISION_DAYS, NUM_SUBSTEPS
        )

    return _one_decision(params, x, action, solve)


@jax.jit
def integrate_rk4(params: HIVParams, x: jax.Array, action: jax.Array) -> jax.Array:
    """Like :func:`integrate` with classical RK4, ``RK4_SUBSTEPS`` steps (the reference scheme)."""

    def solve(rates, y0):
        return rk4_compensated(lambda y: _rhs(rates, y), y0, DECISION_DAYS, RK4_SUBSTEPS)

    return _one_decision(params, x, action, solve)


def reward(x_next: jax.Array, action: jax.Array) -> jax.Array:
    """Raw reward of reaching ``x_next``: ``-(0.1 V + 2e4 eps1^2 + 2e3 eps2^2 - 1e3 E)``."""
    eps = jnp.asarray(ACTIONS)[action]
    v, e = x_next[..., 4], x_next[..., 5]
    return -(0.1 * v + 20000.0 * eps[..., 0] ** 2 + 2000.0 * eps[..., 1] ** 2 - 1000.0 * e)


@functools.cache
def _obs_standardization() -> tuple[np.ndarray, np.ndarray]:
    table = load_presets()["hiv_observation_standardization"]
    return np.asarray(table["mean"], np.float32), np.asarray(table["std"], np.float32)


def observe(x: jax.Array) -> jax.Array:
    """Standardized ``log10`` of the raw state (NaN where an entry is not positive)."""
    mean, std = _obs_standardization()
    return (jnp.log10(x) - mean) / std


def unobserve(obs: jax.Array) -> jax.Array:
    """The raw state of an observation (inverse of :func:`observe`)."""
    mean, std = _obs_standardization()
    return jnp.power(10.0, obs * std + mean)


def is_fault(x: jax.Array) -> jax.Array:
    """True when the raw state has a non-finite or non-positive entry."""
    return ~jnp.all(jnp.isfinite(x) & (x > 0), axis=-1)


@functools.cache
def _preset_table() -> dict[str, np.ndarray]:
    """The 6 preset patients' constants as float32 arrays (computed once)."""
    rows = [HIVParams().perturb(d) for d in load_presets()["hiv_patients"]]
    return {n: np.asarray([getattr(r, n) for r in rows], np.float32) for n in PARAM_NAMES}


class HIV(Environment):
    """The HIV treatment family (stateless; all methods are pure and jittable).

    ``integrator`` picks the scheme of :meth:`step`: ``"etdrk4"`` (default, :func:`integrate`)
    or ``"rk4"`` (:func:`integrate_rk4`, slower; the scheme before the exponential one).
    """

    name = "HIV"
    num_actions = 4
    obs_dim = 6
    max_steps = 200

    def __init__(self, integrator: str = "etdrk4"):
        check_choice("integrator", integrator, INTEGRATORS)
        self.integrator = integrator

    @property
    def spec(self) -> dict[str, Any]:
        steps = {"etdrk4": NUM_SUBSTEPS, "rk4": RK4_SUBSTEPS}[self.integrator]
        return {"name": self.name, "integrator": self.integrator, "substeps": steps}

    @property
    def default_params(self) -> HIVParams:
        return HIVParams()

    def presets(self) -> HIVParams:
        """The 6 patients of the HiP-MDP code (leading axis 6)."""
        return HIVParams(**{n: jnp.asarray(v) for n, v in _preset_table().items()})

    def preset_names(self) -> list[str]:
        """One label per preset, in order."""
        return [f"patient_{i}" for i in range(self.num_presets)]

    def sample_params(self, key: jax.Array, n: int) -> HIVParams:
        """``n`` patients: each :data:`VARIED` constant times ``1 + delta``, delta ~ N(0, 0.25^2).

        ``delta`` is clipped to ``>= MIN_DELTA`` (positivity) and ``f`` is capped at 1.
        """
        deltas = PRIOR_STD * jax.random.normal(key, (len(VARIED), n), dtype=jnp.float32)
        deltas = jnp.maximum(deltas, MIN_DELTA)
        base = HIVParams()
        fields = {name: jnp.full((n,), getattr(base, name), jnp.float32) for name in PARAM_NAMES}
        for i, name in enumerate(VARIED):
            fields[name] = fields[name] * (1.0 + deltas[i])
        fields["f"] = jnp.minimum(fields["f"], MAX_F)
        return HIVParams(**fields)

    def reset(self, key: jax.Array, params: HIVParams) -> tuple[jax.Array, HIVState]:
        """Start at :data:`UNHEALTHY`; ``key`` and ``params`` are unused (deterministic start)."""
        del key, params
        x0 = jnp.asarray(UNHEALTHY)
        return observe(x0), HIVState(x=x0, time=jnp.asarray(0, jnp.int32))

    def step(
        self, key: jax.Array, state: HIVState, action: jax.Array, params: HIVParams
    ) -> tuple[jax.Array, HIVState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One 5-day decision; ``key`` is unused (the dynamics are deterministic).

        ``terminated`` is always false; ``truncated`` once 200 decisions were taken. A faulted
        transition (``info["fault"]``: from or to a state with a non-finite or non-positive
        entry) keeps its state as computed and has a NaN reward.
        """
        del key
        scheme = integrate if self.integrator == "etdrk4" else integrate_rk4
        x_next = scheme(params, state.x, action)
        fault = is_fault(state.x) | is_fault(x_next)
        r = jnp.where(fault, jnp.nan, reward(x_next, action)).astype(jnp.float32)
        time = state.time + 1
        truncated = time >= self.max_steps
        new_state = HIVState(x=x_next, time=time)
        return observe(x_next), new_state, r, jnp.asarray(False), truncated, {"fault": fault}


__all__ = [
    "ACTIONS", "HEALTHY", "HIV", "HIVParams", "HIVState", "UNHEALTHY", "VARIED",
    "derivatives", "integrate", "integrate_rk4", "is_fault", "observe", "reward", "unobserve",
]  # fmt: skip
