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
from dpt_jax.envs.core import rollout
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


@pytest.mark.pipeline
@pytest.mark.parametrize(  # rk4 is the default integrator; etdrk4 in -m slow
    "integrate", [pytest.param(hiv.integrate, marks=pytest.mark.slow), hiv.integrate_rk4],
    ids=["etdrk4", "rk4"],
)
def test_integrate_matches_lsoda_representative(integrate):
    pols = policies()
    cases = [(BASELINE, pols[k]) for k in ("always_0", "always_3", "random", "treat3_76_stop")]
    for i, p in enumerate(preset_dicts()):
        cases.append((p, pols["treat3_60_stop"] if i % 2 else pols["treat3_40_stop"]))
    sampled = ENV.sample_params(jax.random.key(7), 2)
    cases += [(as_dict(sampled, 0), pols["random"]), (as_dict(sampled, 1), pols["treat3_20_stop"])]
    log_err, ret_err = compare(cases, integrate=integrate)
    assert np.all(log_err <= LOG10_TOL), log_err
    assert np.all(ret_err <= RETURN_TOL), ret_err


@pytest.mark.slow
@pytest.mark.parametrize("integrate", [hiv.integrate, hiv.integrate_rk4], ids=["etdrk4", "rk4"])
def test_integrate_matches_lsoda_exhaustive(integrate):
    """Baseline, the 6 presets and 6 sampled patients under every policy of :func:`policies`."""
    sampled = ENV.sample_params(jax.random.key(11), 6)
    patients = [BASELINE, *preset_dicts(), *(as_dict(sampled, i) for i in range(6))]
    cases = [(p, a) for p in patients for a in policies().values()]
    log_err, ret_err = compare(cases, integrate=integrate)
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


def test_steady_states_and_actions():
    np.testing.assert_allclose(np.asarray(hiv.UNHEALTHY), UNHEALTHY)
    np.testing.assert_allclose(np.asarray(hiv.HEALTHY), HEALTHY)
    np.testing.assert_allclose(np.asarray(hiv.ACTIONS), EPS, atol=1e-7)
    assert hiv.UNHEALTHY.dtype == jnp.float32 and hiv.ACTIONS.shape == (4, 2)
    # the unhealthy state is a (rounded) fixed point of the untreated dynamics
    assert np.max(np.abs(ref_rhs(BASELINE, UNHEALTHY, 0, 0) / UNHEALTHY)) < 1e-2


def test_reward_and_observation():
    x = jnp.asarray([1e5, 10.0, 1e3, 20.0, 5e4, 300.0])
    for a in range(4):
        want = -(0.1 * 5e4 + 2e4 * EPS[a, 0] ** 2 + 2e3 * EPS[a, 1] ** 2 - 1e3 * 300.0)
        assert float(hiv.reward(x, a)) == pytest.approx(want, rel=1e-6)
    table = load_presets()["hiv_observation_standardization"]
    want = (np.log10(UNHEALTHY) - np.array(table["mean"])) / np.array(table["std"])
    np.testing.assert_allclose(np.asarray(hiv.observe(hiv.UNHEALTHY)), want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(hiv.unobserve(hiv.observe(x))), np.asarray(x), rtol=1e-5)
    obs, state = ENV.reset(jax.random.key(3), ENV.default_params)
    np.testing.assert_allclose(np.asarray(obs), want, rtol=1e-5, atol=1e-5)
    assert state.x.shape == (6,) and int(state.time) == 0 and obs.shape == (ENV.obs_dim,)


def test_perturb_semantics_and_errors():
    p = hiv.HIVParams().perturb({"k2": 0.12, "f": -0.5, "c": 0.1})
    assert p.k2 == pytest.approx(1e-4 * 1.12) and p.f == pytest.approx(0.17)
    assert p.c == pytest.approx(14.3) and p.k1 == pytest.approx(8e-7)
    for bad, field in (({"nope": 0.1}, "nope"), ({"k1": -1.0}, "k1"), ({"m1": -1.5}, "m1")):
        with pytest.raises(ValueError, match=field):
            hiv.HIVParams().perturb(bad)
    for value in (math.nan, math.inf):
        with pytest.raises(ValueError, match="bE"):
            hiv.HIVParams().perturb({"bE": value})
    with pytest.raises(ValueError, match="f"):
        hiv.HIVParams().perturb({"f": 2.0})  # f would exceed 1
    assert set(hiv.VARIED) <= set(BASELINE) and len(hiv.VARIED) == 12


def test_validation_and_tree_ops():
    for kwargs, field in (({"k1": -1.0}, "k1"), ({"c": math.nan}, "c"), ({"f": 1.5}, "f")):
        with pytest.raises(ValueError, match=field):
            hiv.HIVParams(**kwargs)
    with pytest.raises(ValueError, match="Kd"):
        hiv.HIVParams(Kd=np.array([1.0, 0.0]))
    p = hiv.HIVParams()
    assert [getattr(p, n) for n in BASELINE] == list(BASELINE.values())
    # tracers and placeholders pass through construction
    out = jax.jit(lambda k: hiv.HIVParams(k1=k).k1 * 2)(jnp.float32(1.0))
    assert float(out) == 2.0
    leaves = jax.tree_util.tree_map(lambda _: object(), p)
    assert len(jax.tree_util.tree_leaves(leaves)) == 20
    batched = jax.vmap(lambda x: hiv.HIVParams(k2=x).k2)(jnp.ones(3))
    assert batched.shape == (3,)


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
    rows = load_presets()["hiv_patients"]
    presets = ENV.presets()
    assert ENV.num_presets == 6 and ENV.preset_names() == [f"patient_{i}" for i in range(6)]
    for i, row in enumerate(rows):
        for n in BASELINE:
            want = BASELINE[n] * (1.0 + row.get(n, 0.0))
            assert float(getattr(presets, n)[i]) == pytest.approx(want, rel=1e-6)
    assert ENV.preset(2).m1 == pytest.approx(1e-5 * (1 - 0.805283), rel=1e-6)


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

    obs_v, st_v, r_v, _, _, f_v = vstep(keys, states, actions, presets)
    for i in range(6):
        p = jax.tree_util.tree_map(lambda v, i=i: v[i], presets)
        s = jax.tree_util.tree_map(lambda v, i=i: v[i], states)
        obs, st, r, term, trunc, info = ENV.step(keys[i], s, actions[i], p)  # not under jit
        np.testing.assert_allclose(np.asarray(st_v.x[i]), np.asarray(st.x), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(obs_v[i]), np.asarray(obs), rtol=1e-5, atol=1e-5)
        assert float(r_v[i]) == pytest.approx(float(r), rel=1e-5)
        assert not bool(term) and not bool(trunc) and not bool(info["fault"])
        assert int(st.time) == 1
    # new values, same shapes: no retrace
    vstep(keys, st_v, (actions + 1) % 4, ENV.sample_params(jax.random.key(5), 6))
    vstep(keys, st_v, actions, presets)
    assert not np.any(np.asarray(f_v["fault"]))


@pytest.mark.pipeline
def test_integrator_choice():
    with pytest.raises(ValueError, match="integrator"):
        hiv.HIV(integrator="euler")
    # the scheme is part of what cached artifacts are keyed by
    assert ENV.spec == {"name": "HIV", "integrator": "etdrk4", "substeps": hiv.NUM_SUBSTEPS}
    assert hiv.HIV(integrator="rk4").spec["integrator"] == "rk4"
    params = ENV.presets()
    x = jnp.broadcast_to(hiv.UNHEALTHY, (6, 6))
    for action in range(4):
        a = jnp.full((6,), action)
        fast = jax.vmap(hiv.integrate)(params, x, a)
        slow = jax.vmap(hiv.integrate_rk4)(params, x, a)
        np.testing.assert_allclose(np.log10(fast), np.log10(slow), atol=1e-4)
    state = hiv.HIVState(x=hiv.UNHEALTHY, time=jnp.asarray(0, jnp.int32))
    one = ENV.default_params
    _, s_etd, *_ = ENV.step(jax.random.key(0), state, 3, one)
    _, s_rk4, *_ = hiv.HIV(integrator="rk4").step(jax.random.key(0), state, 3, one)
    np.testing.assert_array_equal(s_etd.x, hiv.integrate(one, hiv.UNHEALTHY, 3))
    np.testing.assert_array_equal(s_rk4.x, hiv.integrate_rk4(one, hiv.UNHEALTHY, 3))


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
    assert bool(hiv.is_fault(jnp.asarray([1.0, 1.0, -1e-3, 1.0, 1.0, 1.0])))
    assert not bool(hiv.is_fault(hiv.HEALTHY))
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
