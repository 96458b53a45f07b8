"""Why cartpole-limited seed 0's learned episode 10 was not foreseen.

Episode 10 of that run was accepted at a moment-matched trajectory risk of 8e-6 and then ran
the cart out to x = 2.18 m (17 steps beyond |x| <= 0.7). This script rebuilds the executed
candidate and measures, per step of the horizon:

(i)   the moment-matched prediction of the cart position (mean, std, per-step and trajectory
      risk), as recorded in the episode file and as recomputed from the rebuilt candidate;
(ii)  the same GP and controller sampled: ``S`` whole trajectories with functions drawn from
      the GP posterior (:func:`safe_pilco.safety.sampling.sample_trajectories`), their mean,
      std, quantiles, per-step violation fraction and the trajectory violation rate with its
      Clopper–Pearson upper bound; also with the GP's noise added at every step, and from the
      realised initial state;
(iii) the realised trajectory, and the GP's one-step predictions along it (standardised
      errors), its predictive std there and the distance to the nearest training input.

Rebuilding the candidate. The run directory keeps only the last two checkpoints (after
episodes 14 and 15), so the GP and controller of episode 10 are rebuilt:

* the GP: an exact GP on the transitions of episodes 0–9 (400 pairs), fitted by the library
  (``next_model`` + ``MGPR.fit`` with the loop's seeds for episode 10, restart 0 started from the
  checkpoint's hyperparameters). Its log evidence is compared with the one recorded in
  ``metrics.csv`` for episode 10.
* the controller: the library's RBF controller, started from the checkpoint's controller and
  fitted (L-BFGS) to what the run recorded of the executed one: the 40 actions it applied at the
  realised states, and the moment-matched means and standard deviations of its predicted
  trajectory (41 × 4 of each). The residuals of that fit are reported.

Usage (one torch thread; about 10 minutes on one core, most of it the controller fit)::

    python benchmarks/unforeseen_case.py [--run DIR] [--samples 2000] [--seed 0]
        [--controller benchmarks/results/unforeseen_case.json]

``--controller`` reuses the rebuilt controller stored in a previous result instead of fitting it
again. Prints the per-step table and the verdict numbers, writes
``benchmarks/results/unforeseen_case.json`` and ``docs/figures/unforeseen_case.png``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import chi2, norm

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RUN = ROOT.parent / "shared" / "data" / "cartpole-limited-seed0-unforeseen"
DEFAULT_JSON = ROOT / "benchmarks" / "results" / "unforeseen_case.json"
DEFAULT_FIGURE = ROOT / "docs" / "figures" / "unforeseen_case.png"
F64 = torch.float64


# --------------------------------------------------------------------------- rebuilding
def rebuild_model(loop: Any, index: int) -> tuple[Any, dict[str, Any]]:
    """The exact GP of learned episode ``index``: fitted on episodes ``0..index-1`` with the
    loop's seeds for that episode, restart 0 from the checkpoint's hyperparameters."""
    from safe_pilco.experiment.builders import next_model
    from safe_pilco.experiment.rollout import training_pairs

    X, Y = training_pairs(loop.episodes[:index], loop.normalizer, loop.features)
    spec = loop.config.model
    model = next_model(loop.config, X, Y, None, seed=loop._seed(index, 5))
    model.load_parameter_state(loop.model.parameter_state())
    t0 = time.perf_counter()
    fit = model.fit(restarts=spec.restarts, maxiter=spec.maxiter, seed=loop._seed(index, 3))
    recorded = next(r for r in loop.rows if int(r["episode"]) == index)
    info = {
        "num_data": int(X.shape[0]),
        "log_evidence_rebuilt": float(fit.log_marginal_likelihood.sum()),
        "log_evidence_recorded": float(recorded["log_evidence"]),
        "lengthscales": model.lengthscales.detach().tolist(),
        "signal_variance": model.signal_variance.detach().tolist(),
        "noise_variance": model.noise_variance.detach().tolist(),
        "noise_floor": float(spec.noise_floor),
        "fit_seconds": round(time.perf_counter() - t0, 1),
    }
    return model, info


def _std(covs: torch.Tensor) -> torch.Tensor:
    return torch.diagonal(covs, dim1=-2, dim2=-1).clamp_min(1e-300).sqrt()


def fit_controller(
    loop: Any, pilco: Any, episode: dict[str, np.ndarray], steps: int, say: Any
) -> dict[str, Any]:
    """Fit ``loop.controller`` (in place) to the recorded actions and moment-matched
    prediction of ``episode``; returns the fit's residuals.

    Loss: ``mean_t,d ((m_td - m*_td) / s*_td)² + 10 mean_t,d (log s_td - log s*_td)²
    + mean_t ((π(x_t) - u_t) / 0.01)²`` (``m*, s*``: recorded predicted means and stds,
    ``x_t, u_t``: realised states and applied actions, raw units).
    """
    ctrl, feats, norm = loop.controller, loop.features, loop.normalizer
    m_star = torch.as_tensor(episode["predicted_means"][1:], dtype=F64)
    s_star = _std(torch.as_tensor(episode["predicted_covs"][1:], dtype=F64))
    z_real = norm.normalize(torch.as_tensor(episode["states"][:-1], dtype=F64))
    u_real = torch.as_tensor(episode["actions"], dtype=F64)

    def loss() -> tuple[torch.Tensor, list[float]]:
        means, covs = pilco.propagate()
        means, covs = norm.to_raw_gaussian(means, covs)
        lm = (((means[1:] - m_star) / s_star) ** 2).mean()
        ls = ((_std(covs[1:]).log() - s_star.log()) ** 2).mean()
        la = (((ctrl(feats.policy_input(z_real)) - u_real) / 0.01) ** 2).mean()
        return lm + 10.0 * ls + la, [float(lm.detach()), float(ls.detach()), float(la.detach())]

    params = [p for p in ctrl.parameters() if p.requires_grad]
    opt = torch.optim.LBFGS(
        params, lr=1.0, max_iter=20, history_size=50, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        opt.zero_grad()
        value, _ = loss()
        value.backward()
        return value

    t0, history = time.perf_counter(), []
    for step in range(steps):
        opt.step(closure)
        with torch.no_grad():
            value, parts = loss()
        history.append(float(value))
        say(f"  controller fit step {step + 1}/{steps}: loss {float(value):.4g} {parts}")
        if float(value) < 1e-3 or (
            len(history) > 3 and history[-4] - history[-1] < 1e-4 * history[-4]
        ):
            break
    return {"steps": len(history), "seconds": round(time.perf_counter() - t0, 1)}


def controller_residuals(
    loop: Any, pilco: Any, episode: dict[str, np.ndarray], estimator: Any
) -> dict[str, float]:
    """How closely the rebuilt controller reproduces what the run recorded of the executed one."""
    norm, feats = loop.normalizer, loop.features
    with torch.no_grad():
        means, covs = pilco.propagate()
        risk = estimator.trajectory_risk(means, covs)
        means, covs = norm.to_raw_gaussian(means, covs)
        z_real = norm.normalize(torch.as_tensor(episode["states"][:-1], dtype=F64))
        u = loop.controller(feats.policy_input(z_real)).numpy()
    m_star = episode["predicted_means"][1:]
    s_star = np.sqrt(np.einsum("tii->ti", episode["predicted_covs"][1:]))
    z_mean = (means[1:].numpy() - m_star) / s_star
    ratio = _std(covs[1:]).numpy() / s_star
    return {
        "action_max_abs_error": float(np.abs(u - episode["actions"]).max()),
        "action_rms_error": float(np.sqrt(((u - episode["actions"]) ** 2).mean())),
        "mean_max_abs_error_in_recorded_std": float(np.abs(z_mean).max()),
        "mean_rms_error_in_recorded_std": float(np.sqrt((z_mean**2).mean())),
        "std_ratio_min": float(ratio.min()),
        "std_ratio_max": float(ratio.max()),
        "moment_matched_risk_rebuilt": float(risk.total),
    }


# ----------------------------------------------------------------------------- sampling
def sample_with_noise(pilco: Any, samples: int, generator: torch.Generator) -> torch.Tensor:
    """Like :func:`~safe_pilco.safety.sampling.sample_trajectories`, with the GP's noise
    ``ε_t ~ N(0, diag σ²_n)`` added to every step: ``z_{t+1} = z_t + f_s(·) + ε_t``; returns
    ``(S, T + 1, D)``. (The library samples the latent dynamics only, as moment matching
    propagates them.)"""
    from safe_pilco.safety.sampling import GPFunctionSamples

    mean, cov = pilco.initial_mean, pilco.initial_cov
    D = mean.shape[0]
    functions = GPFunctionSamples(pilco.model, samples, generator=generator)
    noise_sd = pilco.model.noise_variance.detach().sqrt()
    with torch.no_grad():
        root = torch.linalg.cholesky(cov + 1e-12 * torch.eye(D, dtype=cov.dtype))
        z = mean + torch.randn(samples, D, generator=generator, dtype=F64) @ root.T
        states = [z]
        for _ in range(pilco.horizon):
            u = pilco.controller(pilco.features.policy_input(z))
            step = functions(pilco.features.model_input(z, u))
            z = z + step + noise_sd * torch.randn(samples, D, generator=generator, dtype=F64)
            states.append(z)
    return torch.stack(states, dim=1)


def sampled_summary(
    paths: torch.Tensor, loop: Any, confidence: float, dim: int
) -> tuple[dict[str, Any], np.ndarray]:
    """Per-step statistics of the constrained coordinate and the sampled risk."""
    from safe_pilco.safety.sampling import sampled_risk

    risk = sampled_risk(paths, loop.constraints, normalizer=loop.normalizer, confidence=confidence)
    raw = loop.normalizer.to_raw(paths).numpy()
    x = raw[:, :, dim]
    quantiles = np.quantile(x, [0.01, 0.05, 0.5, 0.95, 0.99], axis=0)
    unsafe = np.zeros(x.shape[0], dtype=bool)
    with torch.no_grad():
        states = torch.as_tensor(raw[:, 1:])
        for c in loop.constraints:
            unsafe |= (c.value(states) > 0).any(-1).numpy()
    summary = {
        "samples": risk.samples,
        "violating": risk.violating,
        "estimate": risk.estimate,
        "confidence": confidence,
        "clopper_pearson_upper": risk.upper_bound,
        "per_step_violation_fraction": risk.per_step.tolist(),
        "mean": x.mean(0).tolist(),
        "std": x.std(0).tolist(),
        "q01": quantiles[0].tolist(),
        "q05": quantiles[1].tolist(),
        "q50": quantiles[2].tolist(),
        "q95": quantiles[3].tolist(),
        "q99": quantiles[4].tolist(),
        "final_std_of_safe_paths": float(x[~unsafe, -1].std()) if (~unsafe).any() else None,
        "final_mean_abs_x_of_violating_paths": (
            float(np.abs(x[unsafe, -1]).mean()) if unsafe.any() else None
        ),
    }
    return summary, unsafe


# ----------------------------------------------------------------------------- one step
def one_step_check(loop: Any, model: Any, episode_index: int) -> dict[str, Any]:
    """The GP's one-step predictions along a realised episode: standardised errors
    ``(Δ - μ) / sqrt(σ²_f + σ²_n)``, the posterior std relative to the prior std, and the
    distance of each input to the nearest training input in lengthscale units."""
    from safe_pilco.experiment.rollout import training_pairs

    Xe, Ye = training_pairs([loop.episodes[episode_index]], loop.normalizer, loop.features)
    with torch.no_grad():
        mu, var = model.predict(Xe)
        sn2 = model.noise_variance.detach()
        z = ((Ye - mu) / (var + sn2).sqrt()).numpy()
        rel = (var / model.signal_variance.detach()).sqrt().numpy()
        ell = model.lengthscales.detach()
        dist = torch.stack(
            [torch.cdist(Xe / ell[d], model.X / ell[d]).min(1).values for d in range(ell.shape[0])],
            dim=-1,
        ).numpy()
    T = z.shape[0]
    return {
        "standardised_error": z.tolist(),
        "max_abs_standardised_error": float(np.abs(z).max()),
        "fraction_abs_error_above_3": float((np.abs(z) > 3).mean()),
        "expected_fraction_above_3_if_calibrated": float(2 * norm.sf(3.0)),
        "rms_standardised_error": float(np.sqrt((z**2).mean())),
        "chi2_total": float((z**2).sum()),
        "chi2_dof": int(z.size),
        "chi2_p_value": float(chi2.sf((z**2).sum(), z.size)),
        "posterior_std_over_prior_std_max": float(rel.max()),
        "posterior_std_over_prior_std_median": float(np.median(rel)),
        "nearest_training_input_lengthscales_max": float(dist.max()),
        "nearest_training_input_lengthscales_median": float(np.median(dist)),
        "steps": T,
    }


def tube_exits(run: Path, loop: Any, dim: int) -> dict[str, dict[str, Any]]:
    """For every learned episode: the steps whose realised coordinate ``dim`` lies more than 3
    recorded moment-matched stds from the recorded mean (what a 3-sigma monitor on the
    moment-matched tube would flag), the first such step, and whether the episode violated."""
    out = {}
    for row in loop.rows:
        if row["kind"] != "learned":
            continue
        e = int(row["episode"])
        arrays = np.load(run / "episodes" / f"{e:03d}.npz")
        x = arrays["states"][1:, dim]
        m = arrays["predicted_means"][1:, dim]
        s = np.sqrt(arrays["predicted_covs"][1:, dim, dim])
        z = np.abs(x - m) / s
        outside = np.flatnonzero(z > 3) + 1
        out[str(e)] = {
            "violations": int(row["violations"]),
            "steps_outside_3_std": int(outside.size),
            "first_step_outside_3_std": int(outside[0]) if outside.size else None,
            "max_abs_z": float(z.max()),
        }
    return out


# -------------------------------------------------------------------------- real system
def real_system(loop: Any, index: int, episode: dict[str, np.ndarray], runs: int) -> dict[str, Any]:
    """The rebuilt controller on the environment itself: episode ``index`` replayed with the
    loop's reset seed for it (same initial state and observation noise), and ``runs`` further
    episodes with other seeds: the fraction that violates, with its exact interval."""
    from safe_pilco.experiment.builders import make_env
    from safe_pilco.experiment.rollout import controller_policy, rollout
    from safe_pilco.safety.sampling import clopper_pearson_upper

    env = make_env(loop.config)
    policy = controller_policy(loop.controller, loop.normalizer, loop.features)
    horizon, subs = loop.config.horizon, loop.config.subs
    replay = rollout(env, policy, horizon, subs=subs, seed=loop._seed(index, 2))
    gap = np.abs(replay.states - episode["states"])
    out: dict[str, Any] = {
        "replay_initial_state_equal": bool(np.array_equal(replay.states[0], episode["states"][0])),
        "replay_violations": int(replay.violations.sum()),
        "replay_max_abs_x": float(np.abs(replay.states[:, 0]).max()),
        "replay_max_state_gap_first_10_steps": float(gap[:11].max()),
        "replay_max_state_gap": float(gap.max()),
    }
    violating = 0
    for r in range(runs):
        ep = rollout(env, policy, horizon, subs=subs, seed=1_000_000 + r)
        violating += int(ep.violations.any())
    env.close()
    lower = _clopper_pearson_lower(violating, runs, 0.95) if runs else 0.0
    out |= {
        "episodes": runs,
        "violating": violating,
        "fraction": violating / runs if runs else None,
        "clopper_pearson_lower": lower,
        "clopper_pearson_upper": clopper_pearson_upper(violating, runs, 0.95) if runs else None,
    }
    return out


# --------------------------------------------------------------------------------- main
def _say(message: str) -> None:
    print(message, flush=True)


def _load_controller(loop: Any, path: Path) -> None:
    saved = json.loads(path.read_text())["rebuilt_controller"]["state"]
    state = {k: torch.tensor(v, dtype=F64) for k, v in saved.items()}
    loop.controller.load_state_dict(loop.controller.state_dict() | state)


def analyse(args: argparse.Namespace) -> dict[str, Any]:
    from safe_pilco.experiment.builders import build_risk_estimator
    from safe_pilco.experiment.loop import load_run
    from safe_pilco.experiment.prediction import predict
    from safe_pilco.safety.sampling import sample_trajectories

    index, dim = args.episode, 0
    with tempfile.TemporaryDirectory() as tmp:  # the data are read from a copy, never written
        run = Path(tmp) / "run"
        shutil.copytree(args.run, run)
        loop = load_run(run)
    episode = {
        k: np.asarray(v)
        for k, v in np.load(Path(args.run) / "episodes" / f"{index:03d}.npz").items()
    }
    row = next(r for r in loop.rows if int(r["episode"]) == index)
    decision = next(d for d in loop.decisions if int(d["episode"]) == index)
    limit = float(loop.config.safety.constraints[0]["high"][0])
    _say(
        f"episode {index}: recorded risk {decision['risk']:.3e}, {row['violations']} violating steps"
    )

    model, model_info = rebuild_model(loop, index)
    _say(
        f"GP rebuilt on {model_info['num_data']} pairs: log evidence "
        f"{model_info['log_evidence_rebuilt']:.3f} (recorded {model_info['log_evidence_recorded']:.3f})"
    )
    loop.model = model
    pilco = loop.pilco()
    estimator = build_risk_estimator(loop.config, loop.constraints, loop.normalizer)
    fit_info: dict[str, Any] = {"source": f"fitted, started from {args.start}/controller.npz"}
    if args.start != "checkpoint":  # the library restores checkpoint/; the older generation
        saved = np.load(Path(args.run) / args.start / "controller.npz")
        loop.controller.load_state_dict({k: torch.as_tensor(saved[k]) for k in saved.files})
    if args.controller is not None:
        _load_controller(loop, args.controller)
        fit_info = {"source": f"loaded from {args.controller.name}"}
    else:
        fit_info |= fit_controller(loop, pilco, episode, args.fit_steps, _say)
    residuals = controller_residuals(loop, pilco, episode, estimator)
    _say(f"controller rebuilt: {residuals}")

    # (i) moment matching: recorded, and recomputed from the rebuilt candidate
    rebuilt = predict(pilco, estimator, loop.normalizer)
    rec_m = episode["predicted_means"][:, dim]
    rec_s = np.sqrt(episode["predicted_covs"][:, dim, dim])
    rec_p = episode["predicted_violation_prob"].sum(-1)

    # (ii) sampled trajectories of the same GP and controller
    gen = torch.Generator().manual_seed(args.seed)
    t0 = time.perf_counter()
    paths = sample_trajectories(pilco, args.samples, generator=gen)
    sample_seconds = time.perf_counter() - t0
    sampled, unsafe = sampled_summary(paths, loop, args.confidence, dim)
    raw_x = loop.normalizer.to_raw(paths).numpy()[:, :, dim]
    shown = np.r_[np.flatnonzero(unsafe)[:4], np.flatnonzero(~unsafe)[:4]]
    examples = {
        "violating": raw_x[shown[unsafe[shown]]].tolist(),
        "safe": raw_x[shown[~unsafe[shown]]].tolist(),
    }
    noisy_paths = sample_with_noise(
        pilco, args.samples, torch.Generator().manual_seed(args.seed + 1)
    )
    noisy, _ = sampled_summary(noisy_paths, loop, args.confidence, dim)

    # where the violating samples start, against the realised initial state
    m0 = loop.initial_mean.numpy()
    s0 = loop.initial_cov.numpy()
    x0_real = episode["states"][0]
    d2_real = float((x0_real - m0) @ np.linalg.solve(s0, x0_real - m0))
    x0_samples = loop.normalizer.to_raw(paths[:, 0]).numpy()
    diff = x0_samples - m0
    d2 = np.einsum("si,si->s", diff, np.linalg.solve(s0, diff.T).T)
    near = np.argsort(
        np.einsum("si,si->s", x0_samples - x0_real, np.linalg.solve(s0, (x0_samples - x0_real).T).T)
    )[: args.neighbours]
    initial = {
        "realised_initial_state": x0_real.tolist(),
        "realised_mahalanobis_sq": d2_real,
        "realised_chi2_tail_probability": float(chi2.sf(d2_real, len(m0))),
        "violation_fraction_samples_at_least_as_far": float(unsafe[d2 >= d2_real].mean()),
        "violation_fraction_samples_nearer_centre": float(unsafe[d2 < d2_real].mean()),
        "neighbours": args.neighbours,
        "violation_fraction_nearest_samples_to_realised_start": float(unsafe[near].mean()),
    }

    # the same GP and controller from the realised initial state (a point)
    pilco.set_initial_state(
        loop.normalizer.normalize(torch.as_tensor(x0_real, dtype=F64)),
        1e-10 * torch.eye(len(m0), dtype=F64),
    )
    from_real = predict(pilco, estimator, loop.normalizer)
    real_paths = sample_trajectories(
        pilco, args.point_samples, generator=torch.Generator().manual_seed(args.seed + 2)
    )
    from_real_sampled, _ = sampled_summary(real_paths, loop, args.confidence, dim)

    # (iii) realised trajectory and one-step check
    x_real = episode["states"][:, dim]
    one_step = one_step_check(loop, model, index)
    one_step_other = {
        str(e): {
            k: v
            for k, v in one_step_check(loop, model, e).items()
            if k not in ("standardised_error",)
        }
        for e in (index - 1, index + 1)
        if 0 <= e < len(loop.episodes)
    }

    T = len(x_real) - 1
    table = []
    for t in range(T + 1):
        table.append(
            {
                "t": t,
                "x_real": float(x_real[t]),
                "mm_mean": float(rec_m[t]),
                "mm_std": float(rec_s[t]),
                "mm_step_risk": float(rec_p[t - 1]) if t else 0.0,
                "mm_rebuilt_mean": float(rebuilt.means[t, dim]),
                "mm_rebuilt_std": float(rebuilt.covs[t, dim, dim].sqrt()),
                "sampled_mean": sampled["mean"][t],
                "sampled_std": sampled["std"][t],
                "sampled_q05": sampled["q05"][t],
                "sampled_q50": sampled["q50"][t],
                "sampled_q95": sampled["q95"][t],
                "sampled_step_violation": sampled["per_step_violation_fraction"][t - 1]
                if t
                else 0.0,
                "z_real_vs_mm": float((x_real[t] - rec_m[t]) / rec_s[t]),
                "real_violates": bool(abs(x_real[t]) > limit) if t else False,
            }
        )
    first_tube_exit = next((r["t"] for r in table if r["t"] and abs(r["z_real_vs_mm"]) > 3), None)
    first_violation = next((r["t"] for r in table if r["real_violates"]), None)
    first_band_exit = next(
        (t for t in range(1, T + 1) if not sampled["q01"][t] <= x_real[t] <= sampled["q99"][t]),
        None,
    )
    tube = tube_exits(Path(args.run), loop, dim)
    real = real_system(loop, index, episode, args.real_episodes)
    mm_risk = float(decision["risk"])
    lower = _clopper_pearson_lower(sampled["violating"], sampled["samples"], args.confidence)
    verdict = {
        "moment_matched_trajectory_risk_recorded": mm_risk,
        "moment_matched_trajectory_risk_rebuilt": residuals["moment_matched_risk_rebuilt"],
        "sampled_risk_estimate": sampled["estimate"],
        "sampled_risk_clopper_pearson_lower": lower,
        "sampled_risk_clopper_pearson_upper": sampled["clopper_pearson_upper"],
        "sampled_over_moment_matched": sampled["estimate"] / max(mm_risk, 1e-300),
        "final_std_sampled_over_moment_matched": sampled["std"][-1] / rec_s[-1],
        "final_std_sampled_safe_paths": sampled["final_std_of_safe_paths"],
        "final_std_moment_matched": float(rec_s[-1]),
        "sampled_risk_with_noise_estimate": noisy["estimate"],
        "sampled_risk_with_noise_upper": noisy["clopper_pearson_upper"],
        "from_realised_start_moment_matched_risk": float(from_real.risk.total),
        "from_realised_start_sampled_risk": from_real_sampled["estimate"],
        "real_system_violation_fraction": real["fraction"],
        "real_system_violation_upper": real["clopper_pearson_upper"],
        "one_step_fraction_above_3": one_step["fraction_abs_error_above_3"],
        "one_step_max_abs_error": one_step["max_abs_standardised_error"],
        "one_step_rms_error": one_step["rms_standardised_error"],
        "first_step_real_outside_3_std_tube": first_tube_exit,
        "first_step_real_outside_sampled_1_99_band": first_band_exit,
        "first_real_violation_step": first_violation,
        "epsilon": float(loop.config.safety.threshold),
    }
    gp_calibrated = (
        one_step["rms_standardised_error"] < 1.5 and one_step["fraction_abs_error_above_3"] < 0.05
    )
    collapsed = lower > 100 * mm_risk and lower > float(loop.config.safety.threshold) / 10
    if collapsed and gp_calibrated:
        verdict["finding"] = (
            "moment matching collapsed a bimodal distribution: the GP's own sampled trajectories "
            "violate far more often than the moment-matched Gaussian says, and the GP's one-step "
            "predictions along the realised trajectory are calibrated"
        )
    elif not gp_calibrated:
        verdict["finding"] = "the GP was confident and wrong along the realised trajectory"
    else:
        verdict["finding"] = "undecided: neither a collapse of the moments nor a miscalibrated GP"
    return {
        "command": "python benchmarks/unforeseen_case.py"
        + (f" --samples {args.samples}" if args.samples != 2000 else "")
        + (f" --seed {args.seed}" if args.seed else "")
        + (f" --start {args.start}" if args.start != "checkpoint" else ""),
        "run": Path(args.run).name,
        "episode": index,
        "limit": limit,
        "recorded": {
            "predicted_risk": mm_risk,
            "violations": int(row["violations"]),
            "realised_cost": float(row["realised_cost"]),
            "predicted_cost": float(row["predicted_cost"]),
            "max_abs_x": float(np.abs(x_real).max()),
        },
        "model": model_info,
        "rebuilt_controller": {
            **fit_info,
            "residuals": residuals,
            "state": {k: v.detach().tolist() for k, v in loop.controller.state_dict().items()},
        },
        "sampled": sampled,
        "sampled_with_noise": noisy,
        "sample_seconds": round(sample_seconds, 1),
        "example_paths": examples,
        "initial_state": initial,
        "from_realised_start": {
            "moment_matched_risk": float(from_real.risk.total),
            "moment_matched_mean_x": from_real.means[:, dim].tolist(),
            "sampled": from_real_sampled,
        },
        "one_step": one_step,
        "one_step_neighbouring_episodes": one_step_other,
        "moment_matched_tube_exits": tube,
        "real_system": real,
        "per_step": table,
        "verdict": verdict,
        "torch_threads": torch.get_num_threads(),
    }


def _clopper_pearson_lower(violations: int, samples: int, confidence: float) -> float:
    """The exact one-sided Clopper–Pearson lower bound ``Beta⁻¹(1 - confidence; k, S - k + 1)``."""
    from scipy.stats import beta

    return (
        0.0
        if violations == 0
        else float(beta.ppf(1 - confidence, violations, samples - violations + 1))
    )


def print_report(result: dict[str, Any]) -> None:
    head = (
        f"{'t':>3} {'x real':>8} {'mm mean':>8} {'mm std':>7} {'mm risk':>9} "
        f"{'smp mean':>8} {'smp std':>7} {'q05':>7} {'q50':>7} {'q95':>7} {'smp viol':>8} {'z real':>8}"
    )
    print(head)
    for r in result["per_step"]:
        print(
            f"{r['t']:>3} {r['x_real']:>8.3f} {r['mm_mean']:>8.3f} {r['mm_std']:>7.4f} "
            f"{r['mm_step_risk']:>9.2e} {r['sampled_mean']:>8.3f} {r['sampled_std']:>7.3f} "
            f"{r['sampled_q05']:>7.3f} {r['sampled_q50']:>7.3f} {r['sampled_q95']:>7.3f} "
            f"{r['sampled_step_violation']:>8.4f} {r['z_real_vs_mm']:>8.1f}"
        )
    print()
    for key, value in result["verdict"].items():
        print(f"{key}: {value:.3e}" if isinstance(value, float) else f"{key}: {value}")
    for key in ("initial_state", "model", "real_system"):
        print(key, json.dumps(result[key]))
    print("controller residuals", json.dumps(result["rebuilt_controller"]["residuals"]))
    print("moment-matched 3-std tube exits per learned episode:")
    for e, info in result["moment_matched_tube_exits"].items():
        print(f"  episode {e}: {info}")
    one = result["one_step"]
    print(
        "one-step check:",
        {k: v for k, v in one.items() if k != "standardised_error"},
    )


def draw_figure(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["per_step"]
    t = np.array([r["t"] for r in rows])
    x = np.array([r["x_real"] for r in rows])
    m = np.array([r["mm_mean"] for r in rows])
    s = np.array([r["mm_std"] for r in rows])
    q05 = np.array(result["sampled"]["q05"])
    q95 = np.array(result["sampled"]["q95"])
    q01 = np.array(result["sampled"]["q01"])
    q99 = np.array(result["sampled"]["q99"])
    limit = result["limit"]
    fig, (ax, bx) = plt.subplots(
        2, 1, figsize=(7.5, 7), sharex=True, gridspec_kw={"height_ratios": [2.2, 1]}
    )
    ax.fill_between(t, q01, q99, color="tab:orange", alpha=0.15, lw=0, label="samples 1–99 %")
    ax.fill_between(t, q05, q95, color="tab:orange", alpha=0.35, lw=0, label="samples 5–95 %")
    for kind, colour in (("safe", "tab:green"), ("violating", "tab:orange")):
        for i, p in enumerate(result["example_paths"][kind]):
            ax.plot(
                t,
                p,
                color=colour,
                lw=0.8,
                alpha=0.9,
                label=f"{kind} sample paths" if i == 0 else None,
            )
    ax.fill_between(
        t, m - 2 * s, m + 2 * s, color="tab:blue", alpha=0.4, lw=0, label="moment matching ±2 std"
    )
    ax.plot(t, m, color="tab:blue", lw=1.2)
    ax.plot(t, x, color="black", lw=1.8, marker="o", ms=3, label="realised (episode 10)")
    for sign in (-1, 1):
        ax.axhline(
            sign * limit,
            color="tab:red",
            ls="--",
            lw=1.2,
            label="track limit" if sign > 0 else None,
        )
    ax.set_ylabel("cart position x [m]")
    v = result["verdict"]
    ax.set_title(
        f"cartpole-limited seed 0, episode 10: moment-matched risk {v['moment_matched_trajectory_risk_recorded']:.1e}, "
        f"sampled {v['sampled_risk_estimate']:.3f} (≤ {v['sampled_risk_clopper_pearson_upper']:.3f})",
        fontsize=9,
    )
    ax.set_ylim(-3.0, 3.0)
    ax.legend(fontsize=7, loc="lower left", ncol=2)
    mm_p = np.array([r["mm_step_risk"] for r in rows])[1:]
    sp = np.array(result["sampled"]["per_step_violation_fraction"])
    bx.semilogy(
        t[1:],
        np.clip(mm_p, 1e-16, None),
        color="tab:blue",
        marker=".",
        label="moment matching P(|x| > limit)",
    )
    bx.semilogy(
        t[1:],
        np.clip(sp, 1e-16, None),
        color="tab:orange",
        marker=".",
        label="fraction of samples beyond the limit",
    )
    bx.axhline(
        result["verdict"]["epsilon"], color="gray", ls=":", lw=1, label="ε (whole trajectory)"
    )
    bx.set_ylim(1e-12, 1.5)
    bx.set_xlabel("step t")
    bx.set_ylabel("per-step violation")
    bx.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--run", type=Path, default=DEFAULT_RUN, help="the run directory (read only)"
    )
    parser.add_argument("--episode", type=int, default=10)
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--point-samples", type=int, default=500)
    parser.add_argument("--neighbours", type=int, default=50)
    parser.add_argument(
        "--real-episodes",
        type=int,
        default=400,
        help="episodes of the rebuilt controller on the environment (other reset seeds)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--confidence", type=float, default=0.95)
    parser.add_argument("--fit-steps", type=int, default=80)
    parser.add_argument(
        "--start",
        choices=("checkpoint", "checkpoint.prev"),
        default="checkpoint",
        help="the checkpoint generation whose controller the fit starts from",
    )
    parser.add_argument(
        "--controller", type=Path, default=None, help="reuse a rebuilt controller (a result JSON)"
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_JSON)
    parser.add_argument("--figure", type=Path, default=DEFAULT_FIGURE)
    args = parser.parse_args(argv)
    if not (args.run / "config.toml").is_file():
        parser.error(f"--run: expected a run directory with config.toml, got {args.run}")
    if args.samples < 1:
        parser.error(f"--samples: expected an integer >= 1, got {args.samples}")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    result = analyse(args)
    result["seconds"] = round(time.perf_counter() - t0, 1)
    print_report(result)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    draw_figure(result, args.figure)
    print(f"wrote {args.out} and {args.figure} ({result['seconds']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
