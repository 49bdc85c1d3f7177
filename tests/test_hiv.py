"""HIV family: against an independent float64 scipy LSODA reference and the facts-sheet numbers."""

from __future__ import annotations

import functools
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from dpt_jax.envs import hiv
from dpt_jax.envs.core import index_tree, rollout
from dpt_jax.envs.presets import load_presets

ENV = hiv.HIV()
BASELINE = {
    "lambda1": 1e4, "d1": 0.01, "k1": 8e-7, "lambda2": 31.98, "d2": 0.01, "f": 0.34, "k2": 1e-4,
    "delta": 0.7, "m1": 1e-5, "m2": 1e-5, "NT": 100.0, "c": 13.0, "rho1": 1.0, "rho2": 1.0,
    "lambdaE": 1.0, "bE": 0.3, "Kb": 100.0, "dE": 0.25, "Kd": 500.0, "deltaE": 0.1,
}  # fmt: skip
EPS = np.array([[0.0, 0.0], [0.7, 0.0], [0.0, 0.3], [0.7, 0.3]])
UNHEALTHY = np.array([163573.0, 5.0, 11945.0, 46.0, 63919.0, 24.0])
HEALTHY = np.array([967839.0, 621.0, 76.0, 6.0, 415.0, 353108.0])
LOG10_TOL = 2e-3
RETURN_TOL = 5e-3


# ------------------------------------------------------------------ independent float64 reference
def ref_rhs(p: dict, x: np.ndarray, e1: float, e2: float) -> np.ndarray:
    """The facts sheet's equations, term by term."""
    T1, T2, T1s, T2s, V, E = x
    I = T1s + T2s
    return np.array(
        [
            p["lambda1"] - p["d1"] * T1 - (1 - e1) * p["k1"] * V * T1,
            p["lambda2"] - p["d2"] * T2 - (1 - p["f"] * e1) * p["k2"] * V * T2,
            (1 - e1) * p["k1"] * V * T1 - p["delta"] * T1s - p["m1"] * E * T1s,
            (1 - p["f"] * e1) * p["k2"] * V * T2 - p["delta"] * T2s - p["m2"] * E * T2s,
            (1 - e2) * p["NT"] * p["delta"] * (T1s + T2s)
            - p["c"] * V
            - ((1 - e1) * p["rho1"] * p["k1"] * T1 + (1 - p["f"] * e1) * p["rho2"] * p["k2"] * T2)
            * V,
            p["lambdaE"]
            + p["bE"] * I / (I + p["Kb"]) * E
            - p["dE"] * I / (I + p["Kd"]) * E
            - p["deltaE"] * E,
        ]
    )


def ref_trajectory(p: dict, actions, x0=UNHEALTHY) -> np.ndarray:
    """Raw states after each decision, LSODA rtol 1e-10 in float64."""
    xs, x = [], np.asarray(x0, np.float64)
    for a in actions:
        e1, e2 = EPS[a]
        sol = solve_ivp(
            lambda _t, y, e1=e1, e2=e2: ref_rhs(p, y, e1, e2),
            (0.0, 5.0),
            x,
            method="LSODA",
            rtol=1e-10,
            atol=1e-10,
        )
        x = sol.y[:, -1]
        xs.append(x)
    return np.array(xs)


def ref_reward(x: np.ndarray, actions) -> np.ndarray:
    e = EPS[np.asarray(actions)]
    return -(0.1 * x[..., 4] + 2e4 * e[..., 0] ** 2 + 2e3 * e[..., 1] ** 2 - 1e3 * x[..., 5])


def as_dict(params: hiv.HIVParams, i: int | None = None) -> dict:
    get = (lambda v: float(v)) if i is None else (lambda v: float(np.asarray(v)[i]))
    return {n: get(getattr(params, n)) for n in BASELINE}


def policies(seed: int = 0) -> dict[str, list[int]]:
    rng = np.random.default_rng(seed)
    out = {f"always_{a}": [a] * 200 for a in range(4)}
    out["random"] = [int(a) for a in rng.integers(0, 4, 200)]
    for k in (20, 40, 60, 76, 80):
        out[f"treat3_{k}_stop"] = [3] * k + [0] * (200 - k)
    out["treat1_76_stop"] = [1] * 76 + [0] * 124
    out["treat2_40_stop"] = [2] * 40 + [0] * 160
    return out


# ------------------------------------------------------------------ JAX side
@functools.partial(jax.jit, static_argnames="integrate")
def jax_trajectories(
    params: hiv.HIVParams, actions: jax.Array, x0: jax.Array, integrate=hiv.integrate
) -> jax.Array:
    """Raw states after each decision for a batch of (patient, action sequence) pairs."""

    def one(p, acts, x):
        def body(x, a):
            x = integrate(p, x, a)
            return x, x

        return jax.lax.scan(body, x, acts)[1]

    return jax.vmap(one)(params, actions, x0)


def compare(
    cases: list[tuple[dict, list[int]]], x0=UNHEALTHY, integrate=hiv.integrate
) -> tuple[np.ndarray, np.ndarray]:
    """Worst |log10 error| and relative return error (of summed |reward|) of each case."""
    params = hiv.HIVParams(
        **{n: jnp.asarray([c[0][n] for c in cases], jnp.float32) for n in BASELINE}
    )
    acts = jnp.asarray([c[1] for c in cases], jnp.int32)
    x0s = jnp.broadcast_to(jnp.asarray(x0, jnp.float32), (len(cases), 6))
    got = np.asarray(jax_trajectories(params, acts, x0s, integrate), np.float64)
    log_err, ret_err = [], []
    for (p, a), x in zip(cases, got, strict=True):
        ref = ref_trajectory(p, a, x0)
        with np.errstate(all="ignore"):
            log_err.append(np.max(np.abs(np.log10(x) - np.log10(ref))))
        r_ref, r_got = ref_reward(ref, a), ref_reward(x, a)
        ret_err.append(abs(r_got.sum() - r_ref.sum()) / np.abs(r_ref).sum())
    return np.nan_to_num(np.array(log_err), nan=np.inf), np.nan_to_num(
        np.array(ret_err), nan=np.inf
    )


@functools.cache
def preset_dicts() -> list[dict]:
    return [as_dict(ENV.presets(), i) for i in range(6)]


def lsoda_cases(exhaustive: bool) -> list[tuple[dict, list[int]]]:
    """Representative: baseline, presets and 2 sampled patients under a few policies.
    Exhaustive: baseline, the 6 presets and 6 sampled patients under every policy."""
    pols = policies()
    if exhaustive:
        sampled = ENV.sample_params(jax.random.key(11), 6)
        patients = [BASELINE, *preset_dicts(), *(as_dict(sampled, i) for i in range(6))]
        return [(p, a) for p in patients for a in pols.values()]
    cases = [(BASELINE, pols[k]) for k in ("always_0", "always_3", "random", "treat3_76_stop")]
    for i, p in enumerate(preset_dicts()):
        cases.append((p, pols["treat3_60_stop"] if i % 2 else pols["treat3_40_stop"]))
    sampled = ENV.sample_params(jax.random.key(7), 2)
    return cases + [(as_dict(sampled, 0), pols["random"]),
                    (as_dict(sampled, 1), pols["treat3_20_stop"])]  # fmt: skip


@pytest.mark.pipeline
@pytest.mark.parametrize(  # the default tier: rk4 on the representative cases; the rest -m slow
    "integrate,exhaustive",
    [
        (hiv.integrate_rk4, False),
        pytest.param(hiv.integrate, False, marks=pytest.mark.slow),
        pytest.param(hiv.integrate, True, marks=pytest.mark.slow),
        pytest.param(hiv.integrate_rk4, True, marks=pytest.mark.slow),
    ],
    ids=["rk4", "etdrk4", "etdrk4-exhaustive", "rk4-exhaustive"],
)
def test_integrate_matches_lsoda(integrate, exhaustive):
    log_err, ret_err = compare(lsoda_cases(exhaustive), integrate=integrate)
    print(f"worst log10 error {log_err.max():.3g}, worst return error {ret_err.max():.3g}")
    assert np.all(log_err <= LOG10_TOL), log_err
    assert np.all(ret_err <= RETURN_TOL), ret_err


def sweep_policies() -> np.ndarray:
    """26 policies: constant 0-3, treat-then-stop after 10..190 decisions, two more, one random."""
    pols = [[a] * 200 for a in range(4)]
    pols += [[3] * k + [0] * (200 - k) for k in range(10, 200, 10)]
    pols += [[1] * 76 + [0] * 124, [2] * 40 + [0] * 160]
    pols.append(list(np.random.default_rng(5).integers(0, 4, 200)))
    return np.asarray(pols, np.int32)


@pytest.mark.slow
def test_schemes_agree_on_100_prior_patients():
    """Stability sweep: 100 prior patients x 26 policies, exponential RK4 against classical RK4.

    No faults in either, and agreement within the accuracy bound on every trajectory that stays
    well-conditioned (no count below 1e-3: below that, rebounds hinge on the last digits of
    tiny counts and the schemes may legitimately differ, see docs/design_notes/envs.md).
    """
    pols = sweep_policies()
    n = 100
    params = ENV.sample_params(jax.random.key(123), n)
    params = jax.tree_util.tree_map(lambda v: jnp.repeat(v, len(pols)), params)
    acts = jnp.asarray(np.tile(pols, (n, 1)))
    x0 = jnp.broadcast_to(hiv.UNHEALTHY, (acts.shape[0], 6))
    got = np.asarray(jax_trajectories(params, acts, x0), np.float64)
    ref = np.asarray(jax_trajectories(params, acts, x0, hiv.integrate_rk4), np.float64)
    for x in (got, ref):
        assert np.all(np.isfinite(x) & (x > 0))
    diff = np.abs(np.log10(got) - np.log10(ref)).max(axis=(1, 2))
    well = np.minimum(got.min(axis=(1, 2)), ref.min(axis=(1, 2))) > 1e-3
    print(f"{well.sum()} well-conditioned, worst {diff[well].max():.3g}, all {diff.max():.3g}")
    assert well.sum() > 0.75 * len(well)  # 2011 of 2600 measured
    assert np.all(diff[well] <= LOG10_TOL)


@pytest.mark.pipeline
@pytest.mark.parametrize(
    "action,expected,start",
    [(0, 3.432e6, UNHEALTHY), (3, 7.022e6, UNHEALTHY), (0, 7.06e10, HEALTHY)],
)
def test_reference_returns(action, expected, start):
    x = jax_trajectories(
        jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32)[None], ENV.default_params),
        jnp.full((1, 200), action, jnp.int32),
        jnp.asarray(start, jnp.float32)[None],
    )[0]
    ret = float(jnp.sum(hiv.reward(x, jnp.full((200,), action))))
    assert ret == pytest.approx(expected, rel=2e-3)


@pytest.mark.pipeline
def test_env_rollout_returns_and_truncation():
    traj = jax.jit(lambda p: rollout(ENV, lambda k, o: jnp.asarray(3), jax.random.key(0), p))(
        ENV.default_params
    )
    assert float(traj.episode_return) == pytest.approx(7.022e6, rel=2e-3)
    assert not bool(traj.any_fault)
    assert not np.any(np.asarray(traj.terminated))
    trunc = np.asarray(traj.truncated)
    assert trunc[-1] and not trunc[:-1].any()


# ------------------------------------------------------------------ pieces
def test_derivatives_match_reference():
    rng = np.random.default_rng(0)
    for a in range(4):
        x = UNHEALTHY * np.exp(rng.normal(0, 1, 6))
        got = np.asarray(hiv.derivatives(ENV.default_params, x, *EPS[a]))
        want = ref_rhs(BASELINE, x, *EPS[a])
        scale = np.abs(want) + 1e-3 * np.abs(x)
        np.testing.assert_array_less(np.abs(got - want), 1e-4 * scale)


def test_reward_and_observation():
    x = np.array([1e5, 10.0, 1e3, 20.0, 5e4, 300.0])
    for a in range(4):
        assert float(hiv.reward(jnp.asarray(x), a)) == pytest.approx(ref_reward(x, a), rel=1e-6)
    table = load_presets()["hiv_observation_standardization"]
    want = (np.log10(UNHEALTHY) - np.array(table["mean"])) / np.array(table["std"])
    obs, state = ENV.reset(jax.random.key(3), ENV.default_params)
    np.testing.assert_allclose(np.asarray(obs), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(hiv.unobserve(obs)), UNHEALTHY, rtol=1e-5)


def test_perturb_scales_the_baseline():
    p = hiv.HIVParams().perturb({"k2": 0.12, "f": -0.5, "c": 0.1})
    assert p.k2 == pytest.approx(1e-4 * 1.12) and p.f == pytest.approx(0.17)
    assert p.c == pytest.approx(14.3) and p.k1 == pytest.approx(8e-7)


@pytest.mark.parametrize(
    "make,field",
    [
        (lambda: hiv.HIVParams().perturb({"nope": 0.1}), "nope"),
        (lambda: hiv.HIVParams().perturb({"m1": -1.5}), "m1"),
        (lambda: hiv.HIVParams().perturb({"bE": math.nan}), "bE"),
        (lambda: hiv.HIVParams().perturb({"f": 2.0}), "f"),  # f would exceed 1
        (lambda: hiv.HIVParams(k1=-1.0), "k1"),
        (lambda: hiv.HIVParams(c=math.inf), "c"),
        (lambda: hiv.HIVParams(Kd=np.array([1.0, 0.0])), "Kd"),
        (lambda: hiv.HIV(integrator="euler"), "integrator"),
    ],
)
def test_validation_names_the_field(make, field):
    with pytest.raises(ValueError, match=field):
        make()


def test_sampler():
    key = jax.random.key(42)
    batch = ENV.sample_params(key, 4000)
    again = ENV.sample_params(key, 4000)
    other = ENV.sample_params(jax.random.key(43), 4000)
    for n in BASELINE:
        v = np.asarray(getattr(batch, n))
        assert v.shape == (4000,) and v.dtype == np.float32 and np.all(v > 0)
        np.testing.assert_array_equal(v, np.asarray(getattr(again, n)))
        delta = v / BASELINE[n] - 1.0
        if n in hiv.VARIED:
            assert not np.array_equal(v, np.asarray(getattr(other, n)))
            core = delta if n != "f" else delta[v < 1.0]
            assert abs(np.std(core) - 0.25) < 0.015, n
            assert abs(np.mean(core)) < 0.015, n
            assert delta.min() >= hiv.MIN_DELTA - 1e-6
        else:
            np.testing.assert_allclose(delta, 0.0, atol=1e-6)
    assert np.all(np.asarray(batch.f) <= 1.0)


def test_presets_match_json():
    presets = ENV.presets()
    for i, row in enumerate(load_presets()["hiv_patients"]):
        for n in BASELINE:
            want = BASELINE[n] * (1.0 + row.get(n, 0.0))
            assert float(getattr(presets, n)[i]) == pytest.approx(want, rel=1e-6)


@pytest.mark.pipeline
def test_jit_vmap_and_no_retrace():
    presets = ENV.presets()
    _, state = ENV.reset(jax.random.key(0), ENV.default_params)
    states = jax.tree_util.tree_map(lambda v: jnp.stack([v] * 6), state)
    actions = jnp.arange(6) % 4
    keys = jax.random.split(jax.random.key(1), 6)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def vstep(k, s, a, p):
        return jax.vmap(ENV.step)(k, s, a, p)

    out = vstep(keys, states, actions, presets)
    for i in range(6):
        one = ENV.step(keys[i], *index_tree((states, actions, presets), i))  # not under jit
        chex.assert_trees_all_close(index_tree(out, i), one, rtol=1e-5, atol=1e-5)
    # new values, same shapes: no retrace
    vstep(keys, out[1], (actions + 1) % 4, ENV.sample_params(jax.random.key(5), 6))


@pytest.mark.pipeline
def test_fault_flag():
    params = ENV.default_params
    for bad in (-1.0, math.nan, 0.0, math.inf):
        x = np.array(UNHEALTHY, np.float32)
        x[3] = bad
        state = hiv.HIVState(x=jnp.asarray(x), time=jnp.asarray(0, jnp.int32))
        _, new, r, _, _, info = jax.jit(ENV.step)(jax.random.key(0), state, 0, params)
        assert bool(info["fault"]) and math.isnan(float(r)), bad
        if not np.isfinite(bad):
            assert not np.all(np.isfinite(np.asarray(new.x)))  # garbage stays visible
    # absurd rates make each fixed-step scheme blow up: flagged, never finite. The exponential
    # scheme treats T2's loss exactly, so it needs a stiff mode it treats explicitly (V's clearance)
    cases = [(ENV, {"c": 1000.0}), (hiv.HIV(integrator="rk4"), {"k2": 2000.0})]
    for env, deltas in cases:
        wild = hiv.HIVParams().perturb(deltas)
        traj = jax.jit(
            lambda p, env=env: rollout(env, lambda k, o: jnp.asarray(0), jax.random.key(0), p, 5)
        )(wild)
        assert bool(traj.any_fault), deltas
        assert not np.isfinite(float(traj.episode_return)), deltas
