"""Mode weights and stiff directions: the default against exact masses, beside BlackJAX.

Imported by ``bench_distributions`` (its second and third tables). For each target with
several modes (``exact_targets.MULTIMODAL_TARGETS``) the default runs at n particles for
``seeds`` seeds and its share of each mode is compared with the exact mass, in binomial
standard errors of one run (sqrt(m (1 - m) / n)) for the mean share over the seeds; beside
it, where the target can be written in JAX (the double wells and the mixture: no equality
set), BlackJAX's adaptive tempered SMC (random-walk mutations, target ESS 0.5, 50 mutations
per temperature, from the uniform prior on the box) and BlackJAX SVGD (RBF kernel, Adam,
the box ignored: it cuts less than 0.3 % of these targets' mass), timed with their compile
time as a user meets it (a fresh sampler per target). "time to target" is the mean wall
time of a run when the mean share over the seeds is within 3 standard errors of every mass
(else "not reached"). For the stiff targets (``exact_targets.STIFF_TARGETS``) the rows give
each eigen-direction's variance ratio and the mean's error in exact standard deviations,
pooled over the seeds, beside the same numbers for as many exact draws (the noise an exact
sampler has at that size).
"""
from __future__ import annotations

import time
from typing import Dict, List

import numpy as np

from drake_svgd import SvgdOptions, SvgdSolver
from drake_svgd.problems.exact_targets import (
    MULTIMODAL_TARGETS,
    STIFF_TARGETS,
    direction_scores,
    make_exact_target,
    mode_scores,
)

#: Mean share within this many binomial standard errors of one run: the target reached.
MODE_TARGET_SE = 3.0


def _default(target, n: int, seed: int):
    prog, x = target.build()
    t = time.perf_counter()
    result = SvgdSolver().Solve(prog, None, SvgdOptions(num_particles=n, alpha=target.alpha,
                                                        seed=seed))
    return result.GetParticles(x), time.perf_counter() - t, result


def _jax_log_density(target):
    """log p up to a constant for the targets JAX can write (None for the others)."""
    import jax.numpy as jnp
    if target.name == "double_well":
        alpha = target.alpha

        def log_p(x):
            return -alpha * (4.0 * (x[0] ** 2 - 1.0) ** 2 + 0.3 * x[0]
                             + 0.5 * jnp.sum(x[1:] ** 2))
        return log_p, 3.0
    if target.name == "three_modes":
        from drake_svgd.problems.exact_targets import (
            THREE_MODE_CENTRES,
            THREE_MODE_SD,
            THREE_MODE_WEIGHTS,
        )
        c, w = jnp.asarray(THREE_MODE_CENTRES), jnp.asarray(THREE_MODE_WEIGHTS)

        def log_p(x):
            d2 = jnp.sum((x[None, :] - c) ** 2, axis=1)
            return jnp.log(jnp.sum(w * jnp.exp(-d2 / (2.0 * THREE_MODE_SD ** 2))))
        return log_p, 6.0
    return None


def blackjax_tempered_smc(target, n: int, seed: int):
    """BlackJAX adaptive tempered SMC from the uniform on the box; (X, wall seconds)."""
    import blackjax
    import jax
    import jax.numpy as jnp
    from blackjax.mcmc import random_walk
    from blackjax.smc import resampling
    log_p, half = _jax_log_density(target)
    d = target.num_vars
    kernel = random_walk.build_additive_step()

    def mutation(key, state, log_density, sigma):
        return kernel(key, state, log_density, random_walk.normal(sigma))

    def log_prior(x):
        return jnp.where(jnp.all(jnp.abs(x) <= half), 0.0, -jnp.inf)

    sigma = 0.3 * jnp.ones((1, d)) / np.sqrt(target.alpha)
    t = time.perf_counter()
    smc = blackjax.adaptive_tempered_smc(log_prior, log_p, mutation, random_walk.init,
                                         {"sigma": sigma}, resampling.systematic, 0.5,
                                         num_mcmc_steps=50)
    key = jax.random.PRNGKey(seed)
    state = smc.init(jax.random.uniform(key, (n, d), minval=-half, maxval=half))
    step = jax.jit(smc.step)
    while float(state.tempering_param) < 1.0:
        key, sub = jax.random.split(key)
        state, _ = step(sub, state)
    X = np.asarray(jax.block_until_ready(state.particles))
    return X, time.perf_counter() - t


def blackjax_svgd(target, n: int, seed: int, steps: int = 1000):
    """BlackJAX SVGD (RBF kernel with the median heuristic, Adam 0.05) from the uniform on
    the box; (X, wall seconds)."""
    import blackjax
    import jax
    import optax
    from blackjax.vi.svgd import rbf_kernel, update_median_heuristic
    log_p, half = _jax_log_density(target)
    t = time.perf_counter()
    svgd = blackjax.svgd(jax.grad(log_p), optax.adam(0.05), rbf_kernel,
                         update_median_heuristic)
    key = jax.random.PRNGKey(seed)
    state = svgd.init(jax.random.uniform(key, (n, target.num_vars), minval=-half,
                                         maxval=half))
    step = jax.jit(svgd.step)
    for _ in range(steps):
        state = step(state)
    X = np.asarray(jax.block_until_ready(state.particles))
    return X, time.perf_counter() - t


def mode_rows(n: int, seeds: int, peers: bool = True, log=print) -> List[Dict]:
    rows = []
    runners = {"drake_svgd default": lambda t, s: _default(t, n, s)[:2]}
    if peers:
        runners["blackjax tempered SMC"] = lambda t, s: blackjax_tempered_smc(t, n, s)
        runners["blackjax SVGD"] = lambda t, s: blackjax_svgd(t, n, s)
    for name, kw in MULTIMODAL_TARGETS:
        target = make_exact_target(name, **kw)
        for method, run in runners.items():
            if method != "drake_svgd default":
                try:
                    if _jax_log_density(target) is None:
                        rows.append({"target": target.label, "method": method,
                                     "note": "not applicable (an equality set)"})
                        continue
                except ImportError as exc:
                    rows.append({"target": target.label, "method": method,
                                 "note": f"not installed ({exc}); pip install -e .[bench]"})
                    continue
            log(f"{target.label}: {method}, {seeds} seeds ...")
            shares, walls = [], []
            for seed in range(seeds):
                X, wall = run(target, seed)
                shares.append(mode_scores(target, X)["shares"])
                walls.append(wall)
            mean = np.mean(shares, axis=0)
            se = np.sqrt(target.mode_masses * (1 - target.mode_masses) / n)
            errors = (mean - target.mode_masses) / se
            reached = bool(np.all(np.abs(errors) <= MODE_TARGET_SE))
            rows.append({"target": target.label, "method": method, "n": n, "seeds": seeds,
                         "masses": target.mode_masses.tolist(), "shares": mean.tolist(),
                         "errors_se": errors.tolist(),
                         "worst_seed_se": float(np.max(np.abs(
                             (np.asarray(shares) - target.mode_masses) / se))),
                         "wall_s": float(np.mean(walls)), "first_wall_s": float(walls[0]),
                         "reached": reached})
    return rows


def stiff_rows(n: int, seeds: int, dims=(20, 100), log=print) -> List[Dict]:
    rows = []
    for name, kw in STIFF_TARGETS:
        if kw["num_vars"] not in dims:
            continue
        target = make_exact_target(name, **kw)
        log(f"{target.label}: default, {seeds} seeds ...")
        X, walls, statuses = [], [], []
        for seed in range(seeds):
            particles, wall, result = _default(target, n, seed)
            X.append(particles)
            walls.append(wall)
            statuses.append(result.status.value)
        ours = _pooled_directions(target, X)
        exact = _pooled_directions(target, [target.sample(n, np.random.default_rng(100 + s))
                                            for s in range(seeds)])
        rows.append({"target": target.label, "n": n, "seeds": seeds, **ours,
                     **{f"exact_{k}": v for k, v in exact.items()},
                     "wall_s": float(np.mean(walls)), "statuses": statuses})
    return rows


def _pooled_directions(target, sets) -> Dict[str, float]:
    ratios = np.mean([direction_scores(target, X)["variance_ratios"] for X in sets], axis=0)
    errors = np.mean([direction_scores(target, X)["mean_errors"] for X in sets], axis=0)
    return {"worst_variance_ratio_error": float(np.max(np.abs(ratios - 1.0))),
            "min_variance_ratio": float(ratios.min()),
            "max_variance_ratio": float(ratios.max()),
            "worst_mean_error_sd": float(np.max(np.abs(errors)))}


def mode_markdown(rows: List[Dict]) -> str:
    lines = ["| target | method | exact masses | mean share | error (SE) | worst seed (SE) "
             "| time / run s | first run s | time to target |",
             "|---|---|---|---|---:|---:|---:|---:|---|"]
    for r in rows:
        if "note" in r:
            lines.append(f"| {r['target']} | {r['method']} | {r['note']} | | | | | | |")
            continue
        masses = " / ".join(f"{x:.3f}" for x in r["masses"])
        shares = " / ".join(f"{x:.3f}" for x in r["shares"])
        reached = f"{r['wall_s']:.2f} s" if r["reached"] else "not reached"
        lines.append(
            f"| {r['target']} | {r['method']} | {masses} | {shares} "
            f"| {max(abs(e) for e in r['errors_se']):.1f} | {r['worst_seed_se']:.1f} "
            f"| {r['wall_s']:.2f} | {r['first_wall_s']:.2f} | {reached} |")
    return "\n".join(lines)


def stiff_markdown(rows: List[Dict]) -> str:
    lines = ["| target | n x seeds | variance ratio (min, max) | worst |ratio - 1| (exact draws) "
             "| worst mean error sd (exact draws) | time / run s | statuses |",
             "|---|---|---|---:|---:|---:|---|"]
    for r in rows:
        lines.append(
            f"| {r['target']} | {r['n']} x {r['seeds']} | {r['min_variance_ratio']:.2f}, "
            f"{r['max_variance_ratio']:.2f} | {r['worst_variance_ratio_error']:.2f} "
            f"({r['exact_worst_variance_ratio_error']:.2f}) | {r['worst_mean_error_sd']:.2f} "
            f"({r['exact_worst_mean_error_sd']:.2f}) | {r['wall_s']:.1f} "
            f"| {', '.join(sorted(set(r['statuses'])))} |")
    return "\n".join(lines)
