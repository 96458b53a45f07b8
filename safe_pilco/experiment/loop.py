"""The PILCO learning loop: random rollouts, then {fit model, optimise policy, roll out} × N.

Every episode is saved to the run directory and the run is checkpointed after each one (see
:mod:`safe_pilco.experiment.run_directory`), so an interrupted run resumes without losing or
repeating episodes. All randomness is derived from ``(seed, episode index)``, so a resumed run
continues exactly as the uninterrupted one would have. The objects of the algorithm are built
from the configuration by :mod:`safe_pilco.experiment.builders`.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from ..errors import NumericalError
from ..models import MGPR, FitResult, SparseMGPR
from ..moments import fused
from ..pilco import PILCO
from ..policy.controllers import Controller
from ..policy.features import StateFeatures
from ..safety.filter import FilteredPolicy, filter_from_config
from ..safety.monitor import MonitoredPolicy, TubeMonitor
from ..safety.mpc import mpc_from_config
from ..safety.risk import RiskEstimator
from ..safety.safe_pilco import SafeDecision
from ..transforms import StateNormalizer
from .builders import (
    build_backup_controller,
    build_constraints,
    build_controller,
    build_cost,
    build_monitor_dims,
    build_normalizer,
    build_pilco,
    build_risk_estimator,
    build_safe_pilco,
    build_verifier,
    make_env,
    next_model,
)
from .config import ConfigError, ExperimentConfig, to_toml, validate
from .prediction import Prediction, predict
from .rollout import Episode, Policy, controller_policy, random_policy, rollout, training_pairs
from .run_directory import (
    RunDirectory,
    RunLock,
    atomic_write_npz,
    atomic_write_text,
    load_npz,
    metrics_csv,
    sha256,
)

Progress = Callable[[str], None]


def _success(config: ExperimentConfig, episode: Episode, step_costs: np.ndarray) -> bool:
    spec = config.success
    if spec.type == "terminated":
        return episode.terminated
    if spec.type == "no_termination":
        return (not episode.terminated) and episode.length == config.horizon
    if episode.length < config.horizon or episode.length < spec.steps:
        return False
    return bool(step_costs[-spec.steps :].mean() <= spec.threshold)


class LearningLoop:
    """One run of the loop in a run directory (new, or resumed from its checkpoint).

    Example:
        >>> import tempfile
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars", ["horizon=3", "random_rollouts=2", "iterations=0", "threads=1"])
        >>> with tempfile.TemporaryDirectory() as run_dir:
        ...     loop = LearningLoop(config, run_dir, progress=lambda message: None)
        ...     rows = loop.run_all()  # two random episodes, nothing learned
        ...     again = LearningLoop(config, run_dir)
        ...     finished = again.restore()  # from the checkpoint
        >>> [row["kind"] for row in rows], loop.total_episodes, finished, again.episodes[1].states.shape
        (['random', 'random'], 2, 2, (4, 4))
        >>> again.pilco()
        Traceback (most recent call last):
        ...
        ValueError: ...: the run has no learned model and controller yet
    """

    def __init__(
        self, config: ExperimentConfig, run_dir: Path | str, *, progress: Progress | None = None
    ):
        self.config: ExperimentConfig = validate(config)
        self.run = RunDirectory(run_dir)
        self.say: Progress = progress or (lambda message: print(message, flush=True))
        self.env = make_env(config)
        obs_space, act_space = self.env.observation_space, self.env.action_space
        if not isinstance(act_space, gym.spaces.Box) or not isinstance(obs_space, gym.spaces.Box):
            raise ConfigError(f"env: {config.env!r} needs Box observation and action spaces")
        self.state_dim = int(np.prod(obs_space.shape))
        self.action_dim = int(np.prod(act_space.shape))
        self.features = StateFeatures(self.state_dim, tuple(config.angle_dims))
        init = config.initial_state
        if len(init.mean) != self.state_dim:
            raise ConfigError(
                f"initial_state.mean: expected {self.state_dim} numbers for {config.env!r}, got {len(init.mean)}"
            )
        self.initial_mean = torch.tensor(init.mean, dtype=torch.float64)
        self.initial_cov = torch.diag(torch.tensor(init.std, dtype=torch.float64) ** 2)
        max_action = config.controller.max_action or list(np.asarray(act_space.high, float))
        if len(max_action) != self.action_dim:
            raise ConfigError(
                f"controller.max_action: expected {self.action_dim} numbers, got {len(max_action)}"
            )
        self.max_action = torch.tensor(max_action, dtype=torch.float64)
        self.raw_cost = build_cost(config, self.features)
        self.constraints = build_constraints(config, self.state_dim)
        self.safety = config.safety
        monitoring = self.safety.monitor != "off"
        self.monitor_dims = (
            build_monitor_dims(config, self.constraints, self.state_dim) if monitoring else ()
        )
        self.backup_controller = (
            build_backup_controller(
                config,
                self.state_dim,
                np.asarray(act_space.low, float),
                np.asarray(act_space.high, float),
            )
            if self.safety.monitor == "controller"
            else None
        )
        self.penalty = float(self.safety.penalty)
        self.last_accepted: dict[str, torch.Tensor] | None = None
        self.decisions: list[dict[str, Any]] = []
        self.episodes: list[Episode] = []
        self.rows: list[dict[str, Any]] = []
        self.normalizer: StateNormalizer | None = None
        self.model: MGPR | None = None
        self.controller: Controller | None = None

    # ------------------------------------------------------------------------------ set-up
    @property
    def total_episodes(self) -> int:
        """The episodes of the whole run: ``random_rollouts + iterations`` (a rejected iteration
        counts as one, with no episode file).

        Example:
            >>> import tempfile
            >>> from safe_pilco.experiment.config import load_experiment
            >>> with tempfile.TemporaryDirectory() as run_dir:
            ...     config = load_experiment("linear-cars", ["random_rollouts=3", "iterations=2"])
            ...     LearningLoop(config, run_dir).total_episodes  # nothing is run or written
            5
        """
        return self.config.random_rollouts + self.config.iterations

    def _seed(self, episode: int, salt: int) -> int:
        return (self.config.seed * 1_000_003 + episode * 101 + salt) % (2**31 - 1)

    def _new_controller(self) -> Controller:
        assert self.normalizer is not None
        return build_controller(
            self.config,
            self.features,
            self.normalizer,
            self.initial_mean,
            self.initial_cov,
            self.max_action,
            seed=self._seed(0, 7),
        )

    # ---------------------------------------------------------------------- persistence
    def _save(
        self,
        index: int,
        episode: Episode | None,
        predictions: dict[str, np.ndarray],
        row: dict[str, Any],
    ) -> None:
        """Record iteration ``index``: its episode (``None`` when no policy could be run)."""
        self.rows.append(row)
        if episode is not None:
            self.episodes.append(episode)
            atomic_write_npz(self.run.episode_path(index), episode.to_arrays() | predictions)
            atomic_write_npz(self.run.root / "data.npz", self._data_arrays())
        atomic_write_text(self.run.root / "metrics.csv", metrics_csv(self.rows))
        self._write_decisions()
        checkpoint: dict[str, dict[str, np.ndarray]] = {}
        if self.model is not None:  # the unconstrained parameters: they round-trip exactly
            checkpoint["model"] = _arrays(self.model.parameter_state())
        if self.controller is not None:
            checkpoint["controller"] = _arrays(self.controller.state_dict())
        if self.last_accepted is not None:
            checkpoint["last_accepted"] = _arrays(self.last_accepted)
        files = self._episode_indices()
        state = {
            "iterations_done": len(self.rows),
            "rows": self.rows,
            "episode_files": files,
            "episode_checksums": [sha256(self.run.episode_path(i)) for i in files],
            "normalizer": None if self.normalizer is None else self.normalizer.state_dict(),
            "penalty": self.penalty,
            "decisions": self.decisions,
        }
        self.run.write_checkpoint(state, checkpoint)

    def _data_arrays(self) -> dict[str, np.ndarray]:
        eps = self.episodes
        return {
            "episode": np.concatenate(
                [np.full(e.length, i) for i, e in zip(self._episode_indices(), eps, strict=True)]
            ),
            "state": np.concatenate([e.states[:-1] for e in eps]),
            "action": np.concatenate([e.actions for e in eps]),
            "next_state": np.concatenate([e.states[1:] for e in eps]),
            "reward": np.concatenate([e.rewards for e in eps]),
            "violation": np.concatenate([e.violations for e in eps]),
        }

    def _write_decisions(self) -> None:
        text = "".join(json.dumps(d) + "\n" for d in self.decisions)
        atomic_write_text(self.run.root / "decisions.jsonl", text)

    def _episode_indices(self) -> list[int]:
        return [int(r["episode"]) for r in self.rows if r["kind"] != "rejected"]

    def restore(self) -> int:
        """Load the newest usable checkpoint (if any); returns the number of finished episodes.

        Nothing in the run directory is written. A generation whose episode files or model
        cannot be used is skipped for the previous one, with a
        :class:`~safe_pilco.experiment.run_directory.CheckpointWarning` naming the file; when none can be used,
        :class:`~safe_pilco.errors.RunDirectoryError` says why.
        """
        restored = self.run.read_checkpoint(self._restored_state)
        if restored is None:
            return 0
        for key, value in restored.items():
            setattr(self, key, value)
        return len(self.rows)

    def _restored_state(
        self, state: dict[str, Any], arrays: dict[str, dict[str, np.ndarray]]
    ) -> dict[str, Any]:
        """The loop's attributes rebuilt from one checkpoint generation (``self`` untouched);
        :class:`ValueError` naming the file or the key when the generation cannot be used."""
        try:
            files = [int(i) for i in state["episode_files"]]
            digests = list(state["episode_checksums"])
            done = int(state["iterations_done"])
            out: dict[str, Any] = {
                "rows": list(state["rows"])[:done],
                "penalty": float(state["penalty"]),
                "decisions": list(state["decisions"]),
            }
            normalizer = state.get("normalizer")
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{self.run.checkpoint_dir}: state.json lacks {exc}") from exc
        if len(out["rows"]) != done or len(files) != len(digests):
            raise ValueError(f"{self.run.checkpoint_dir}: state.json is inconsistent")
        episodes = []
        for i, digest in zip(files, digests, strict=True):
            path = self.run.episode_path(i)
            if not path.exists() or sha256(path) != digest:
                raise ValueError(f"{path}: missing or does not match the checkpoint's checksum")
            episodes.append(Episode.from_arrays(load_npz(path)))
        out["episodes"] = episodes
        out["normalizer"] = (
            None if normalizer is None else StateNormalizer.from_state_dict(normalizer)
        )
        out["last_accepted"] = (
            {k: torch.as_tensor(v) for k, v in arrays["last_accepted"].items()}
            if "last_accepted" in arrays
            else None
        )
        restoring, self.episodes, self.normalizer = (
            (self.episodes, self.normalizer),
            episodes,
            out["normalizer"],
        )
        try:
            out["controller"] = out["model"] = None
            if "controller" in arrays:
                controller = self._new_controller()
                try:
                    controller.load_state_dict(
                        {k: torch.as_tensor(v) for k, v in arrays["controller"].items()}
                    )
                except (RuntimeError, KeyError) as exc:
                    raise ValueError(f"controller.npz: cannot be loaded ({exc})") from exc
                out["controller"] = controller
            if "model" in arrays:
                out["model"] = self._restored_model(arrays["model"])
        finally:
            self.episodes, self.normalizer = restoring
        return out

    def _restored_model(self, saved: dict[str, np.ndarray]) -> MGPR:
        """The dynamics GP of a checkpoint, on the data of the restored episodes."""
        X, Y = self._training_data()
        floor = self.config.model.noise_floor
        params = {k: torch.as_tensor(v) for k, v in saved.items()}
        if "lengthscales" in params:  # format 2: transformed values, converted as well as can be
            params = {
                "_log_lengthscales": params["lengthscales"].log(),
                "_log_signal_variance": params["signal_variance"].log(),
                "_raw_noise": (params["noise_variance"] - floor).log(),
                **({"_inducing": params["inducing"]} if "inducing" in params else {}),
            }
        if "_inducing" in params:
            model: MGPR = SparseMGPR(X, Y, inducing=params["_inducing"], noise_floor=floor)
        else:
            model = MGPR(X, Y, noise_floor=floor)
        try:
            model.load_parameter_state(params)
        except ValueError as exc:
            raise ValueError(f"model.npz: {exc}") from exc
        return model

    def _write_derived_files(self) -> None:
        """Regenerate ``metrics.csv``, ``decisions.jsonl`` and ``data.npz`` from the restored
        state (a file of an episode that was being written when the run stopped is rewritten
        when that episode is recomputed)."""
        atomic_write_text(self.run.root / "metrics.csv", metrics_csv(self.rows))
        self._write_decisions()
        if self.episodes:
            atomic_write_npz(self.run.root / "data.npz", self._data_arrays())

    # --------------------------------------------------------------------------- the loop
    def _training_data(self) -> tuple[torch.Tensor, torch.Tensor]:
        assert self.normalizer is not None
        X, Y = training_pairs(self.episodes, self.normalizer, self.features)
        limit = self.config.model.max_data
        if limit and X.shape[0] > limit:
            X, Y = X[-limit:], Y[-limit:]
        return X, Y

    def run_all(self) -> list[dict[str, Any]]:
        """Run (or continue) the loop to the configured number of episodes.

        The process owns the run directory meanwhile (:class:`~safe_pilco.experiment.run_directory.RunLock`). An
        existing run is continued only when its saved configuration equals this one, every key
        alike; otherwise :class:`~safe_pilco.errors.RunDirectoryError` names the first key that
        differs, and nothing is written.
        """
        torch.set_num_threads(self.config.threads)
        self.run.prepare()
        self._check_saved_config()  # before the lock too: a refused run leaves no trace
        with RunLock(self.run.root):
            return self._run_owned()

    def _check_saved_config(self) -> bool:
        """Whether the run directory has a saved configuration (equal to this one, or raise)."""
        if not self.run.config_path.exists():
            return False
        self.run.check_config(self.config)
        return True

    def _run_owned(self) -> list[dict[str, Any]]:
        if not self._check_saved_config():
            atomic_write_text(self.run.config_path, to_toml(self.config))
        start = self.restore()
        if start:
            self._write_derived_files()
            self.say(f"resuming {self.run.root} after {start} of {self.total_episodes} episodes")
        if max(start, self.config.random_rollouts) < self.total_episodes:
            fused.load_announced(self.say)  # before the first policy search
        for index in range(start, self.total_episodes):
            if index < self.config.random_rollouts:
                self._random_episode(index)
            else:
                self._learned_episode(index)
        self.env.close()
        return self.rows

    def _episode_row(self, index: int, kind: str, episode: Episode, **extra: Any) -> dict[str, Any]:
        states = torch.as_tensor(episode.states[1:], dtype=torch.float64)
        step_costs = self.raw_cost.value(states).numpy()
        return {
            "episode": index,
            "kind": kind,
            "steps": episode.length,
            "realised_cost": float(step_costs.sum()),
            "realised_return": float(episode.rewards.sum()),
            "violations": int(episode.violations.sum()),
            "success": int(_success(self.config, episode, step_costs)),
            **extra,
        }

    def _filtered(self, policy: Policy, model: MGPR, normalizer: StateNormalizer) -> FilteredPolicy:
        """``policy`` behind the run-time safety filter on ``model`` (config table ``filter``)."""
        space = self.env.action_space
        bounds = (space.low, space.high)  # type: ignore[attr-defined]
        filt = filter_from_config(
            self.config, model, self.constraints, bounds, normalizer, self.features
        )
        return FilteredPolicy(policy, filt)

    def _exploration_model(self, index: int) -> tuple[MGPR, StateNormalizer]:
        """A GP on the random episodes so far, only to filter the next random rollout."""
        normalizer = build_normalizer(self.config, self.episodes, self.state_dim)
        X, Y = training_pairs(self.episodes, normalizer, self.features)
        spec = self.config.model
        model = MGPR(X, Y, noise_floor=spec.noise_floor)
        model.fit(spec.restarts, spec.maxiter, seed=self._seed(index, 5))
        return model, normalizer

    def _mpc_episode(self, index: int, t0: float, t1: float, extra: dict[str, Any]) -> None:
        """A learned episode under GP-MPC (no policy search); ``extra``: the model's columns."""
        assert self.model is not None and self.normalizer is not None
        space = self.env.action_space
        bounds = (space.low, space.high)  # type: ignore[attr-defined]
        mpc = mpc_from_config(
            self.config, self.model, self.constraints, bounds, self.normalizer, self.features
        )
        results = []

        def policy(state: np.ndarray) -> np.ndarray:
            results.append(mpc.plan(state))
            return results[-1].action

        episode = self._rollout(policy, index)
        t3 = time.perf_counter()
        arrays = {
            "mpc_seconds": np.array([r.seconds for r in results]),
            "mpc_slack": np.array([r.slack for r in results]),
            "mpc_solved": np.array([r.status == "solved" for r in results]),
            "mpc_planned_states": np.stack([r.states for r in results]),
        }
        row = self._episode_row(
            index, "learned", episode, rollout_seconds=round(t3 - t1, 3), **extra
        )
        self._save(index, episode, arrays, row)
        self.say(
            f"episode {index}: model fit {t1 - t0:.1f} s (n = {extra['num_data']}), GP-MPC "
            f"{1e3 * float(arrays['mpc_seconds'].mean()):.0f} ms per step, rollout "
            f"{t3 - t1:.1f} s, realised "
            f"{row['realised_cost']:.2f}, violations {row['violations']}, success "
            f"{bool(row['success'])}"
        )

    def _rollout(self, policy: Policy, index: int) -> Episode:
        """Episode ``index`` on the environment under ``policy`` (its reset seeded by the index)."""
        return rollout(
            self.env, policy, self.config.horizon, subs=self.config.subs, seed=self._seed(index, 2)
        )

    def _random_episode(self, index: int) -> None:
        t0 = time.perf_counter()
        rng = np.random.default_rng(self._seed(index, 1))
        policy = random_policy(self.env.action_space, rng)
        filtered = None
        if self.config.filter.enabled and self.config.filter.explore and index > 0:
            filtered = self._filtered(policy, *self._exploration_model(index))
        episode = self._rollout(filtered or policy, index)
        seconds = time.perf_counter() - t0
        extra = {} if filtered is None else {"interventions": filtered.interventions}
        row = self._episode_row(
            index, "random", episode, rollout_seconds=round(seconds, 3), **extra
        )
        self._save(index, episode, {} if filtered is None else filtered.arrays(), row)
        self.say(
            f"episode {index}: random rollout, {episode.length} steps in {seconds:.1f} s, "
            f"realised cost {row['realised_cost']:.2f}, violations {row['violations']}"
        )

    def _learned_episode(self, index: int) -> None:
        """Fit the model, search a policy (Safe-PILCO's rule when enabled), predict its
        trajectory, and run it on the environment unless every candidate was rejected."""
        first = self._prepare_learning()
        X, Y = self._training_data()
        t0 = time.perf_counter()
        fit = self._fit_model(X, Y, index)
        t1 = time.perf_counter()
        fitted: dict[str, Any] = {
            "model_seconds": round(t1 - t0, 3),
            "num_data": int(X.shape[0]),
            "log_evidence": round(float(fit.log_marginal_likelihood.sum()), 3),
        }
        if self.config.mpc.enabled:
            return self._mpc_episode(index, t0, t1, fitted)
        pilco = self.pilco()
        estimator = build_risk_estimator(self.config, self.constraints, self.normalizer)
        decision, searched = self._search_policy(pilco, estimator, index, first)
        t2 = time.perf_counter()
        prediction = predict(pilco, estimator, self.normalizer)
        extra = {
            "predicted_cost": round(prediction.cost, 6),
            "predicted_cost_std_bound": round(prediction.cost_std_bound, 6),
            "model_seconds": fitted["model_seconds"],
            "policy_seconds": round(t2 - t1, 3),
            "log_evidence": fitted["log_evidence"],
            "num_data": fitted["num_data"],
            "model_type": _model_type(self.model),
        }
        if prediction.risk is not None:
            extra["predicted_risk"] = round(float(prediction.risk.total), 6)
        if decision is not None:
            extra["rejected_candidates"] = decision.attempts - int(decision.accepted)
            extra["penalty"] = round(decision.penalty, 6)
            extra["decision"] = decision.source
            extra |= _verification_columns(decision)
        if decision is not None and not decision.executable:
            # Nothing judged safe to run: no rollout at all in this iteration.
            row = {"episode": index, "kind": "rejected", "steps": 0, **extra}
            self._save(index, None, {}, row)
            self.say(
                f"iteration {index}: model fit {t1 - t0:.1f} s, policy search {t2 - t1:.1f} s: "
                f"every candidate rejected ({searched}); no policy is judged "
                "safe, nothing was run on the environment"
            )
            return
        episode, filtered, monitored = self._run_policy(index, prediction)
        if filtered is not None:
            extra["interventions"] = filtered.interventions
        t3 = time.perf_counter()
        arrays = prediction.arrays() | ({} if filtered is None else filtered.arrays())
        monitor_text = ""
        if monitored is not None:
            monitor_arrays, monitor_columns, monitor_text = _monitor_record(monitored, episode)
            arrays |= monitor_arrays
            extra |= monitor_columns
        row = self._episode_row(
            index, "learned", episode, rollout_seconds=round(t3 - t2, 3), **extra
        )
        self._save(index, episode, arrays, row)
        risk_text = (
            ""
            if prediction.risk is None
            else f", predicted risk {float(prediction.risk.total):.2e}"
        )
        for note in fit.messages:  # restarts of the GP fit that failed or were rolled back
            self.say(f"episode {index}: GP fit: {note}")
        self.say(
            f"episode {index}: model fit {t1 - t0:.1f} s (n = {X.shape[0]}), policy search "
            f"{t2 - t1:.1f} s ({searched}), prediction and rollout {t3 - t2:.1f} s, predicted "
            f"cost {prediction.cost:.2f} (std <= {prediction.cost_std_bound:.2f}){risk_text}, "
            "realised "
            f"{row['realised_cost']:.2f}, violations {row['violations']}, success "
            f"{bool(row['success'])}{monitor_text}"
        )
        if not math.isfinite(prediction.cost):
            raise NumericalError(f"episode {index}: the predicted cost is not finite")

    def _prepare_learning(self) -> bool:
        """The normaliser (fixed at the first learned episode) and the controller; returns
        whether this is the first learned episode (the controller was just created)."""
        if self.normalizer is None:
            self.normalizer = build_normalizer(self.config, self.episodes, self.state_dim)
        first = self.controller is None
        if first:
            self.controller = self._new_controller()
        return first

    def _fit_model(self, X: Tensor, Y: Tensor, index: int) -> FitResult:
        """Move the dynamics GP to the data ``X: (n, E)``, ``Y: (n, D)`` and fit it."""
        spec = self.config.model
        self.model = next_model(self.config, X, Y, self.model, seed=self._seed(index, 5))
        return self.model.fit(
            restarts=spec.restarts, maxiter=spec.maxiter, seed=self._seed(index, 3)
        )

    def pilco(self) -> PILCO:
        """The PILCO problem of the current model and controller (normalised units)."""
        if self.model is None or self.controller is None or self.normalizer is None:
            raise ValueError(f"{self.run.root}: the run has no learned model and controller yet")
        return build_pilco(
            self.config,
            self.model,
            self.controller,
            self.raw_cost,
            self.normalizer,
            self.initial_mean,
            self.initial_cov,
            self.features,
        )

    def _search_policy(
        self, pilco: PILCO, estimator: RiskEstimator | None, index: int, first: bool
    ) -> tuple[SafeDecision | None, str]:
        """Optimise the controller (in place); with ``safety.enabled``, under Safe-PILCO's
        accept/reject rule. Returns the decision (``None`` without the rule) and a summary."""
        spec = self.config.policy
        restarts = spec.initial_restarts if first else spec.restarts
        if not self.safety.enabled:
            search = pilco.optimize_policy(
                maxiter=spec.maxiter,
                restarts=restarts,
                seed=self._seed(index, 4),
            )
            searched = f"{search.evaluations} evaluations"
            return None, searched + "".join(f"; {m}" for m in search.messages)  # rollbacks
        assert estimator is not None and self.normalizer is not None
        verifier = build_verifier(
            self.config, self.constraints, self.normalizer, seed=self._seed(index, 6)
        )
        safe = build_safe_pilco(self.config, pilco, estimator, self.penalty, verifier)
        safe.last_accepted = self.last_accepted
        decision = safe.optimize_policy(spec.maxiter, restarts, seed=self._seed(index, 4))
        self.penalty, self.last_accepted = safe.penalty, safe.last_accepted
        self.decisions.append({"episode": index, **decision.to_dict()})
        risks = ", ".join(f"{r:.2e}" for r in decision.candidate_risks)
        summary = f"{decision.attempts} attempt(s), candidate risks [{risks}]"
        if verifier is not None:
            bounds = ", ".join(
                "-" if b is None else f"{b:.2e}" for b in decision.candidate_sampled_bounds
            )
            summary += (
                f", sampled bounds [{bounds}] (S = {verifier.samples}, "
                f"{100 * verifier.confidence:g}% Clopper-Pearson)"
            )
        return decision, summary

    def _run_policy(
        self, index: int, prediction: Prediction
    ) -> tuple[Episode, FilteredPolicy | None, MonitoredPolicy | None]:
        """Run the controller on the environment (behind the safety filter when enabled, under
        the monitor of ``prediction`` when ``safety.monitor`` is on)."""
        assert self.controller is not None and self.normalizer is not None
        assert self.model is not None
        policy = controller_policy(self.controller, self.normalizer, self.features)
        filtered = None
        if self.config.filter.enabled:
            filtered = self._filtered(policy, self.model, self.normalizer)
        monitored = None
        if self.safety.monitor != "off":
            monitored = self._monitored(filtered or policy, prediction)
        episode = self._rollout(monitored or filtered or policy, index)
        return episode, filtered, monitored

    def _monitored(self, policy: Policy, prediction: Prediction) -> MonitoredPolicy:
        """``policy`` under the monitor of ``prediction`` (``safety.monitor``, its confidence
        and coordinates) with the backup the action names."""
        assert self.model is not None and self.normalizer is not None
        spec = self.safety
        monitor = TubeMonitor(
            prediction.means.numpy(),
            prediction.covs.numpy(),
            self.monitor_dims,
            spec.monitor_confidence,
        )
        space = self.env.action_space
        low, high = np.asarray(space.low, float), np.asarray(space.high, float)  # type: ignore[attr-defined]
        backup: Policy | None = None
        if spec.monitor == "zero":
            backup = _constant_policy(np.clip(np.zeros(self.action_dim), low, high))
        elif spec.monitor == "filter":
            backup = self._filtered(policy, self.model, self.normalizer)
        elif spec.monitor == "controller":
            backup = self.backup_controller
        return MonitoredPolicy(policy, monitor, spec.monitor, backup)


def _constant_policy(action: np.ndarray) -> Policy:
    """The policy that applies ``action`` at every state."""
    return lambda _state: action.copy()


def _verification_columns(decision: SafeDecision) -> dict[str, Any]:
    """The metrics.csv columns of sampled verification (none without it): the sampled rate
    and its upper bound of the policy run (empty when nothing was run), ``S``, confidence."""
    if decision.verify_samples is None:
        return {}
    out: dict[str, Any] = {
        "verify_samples": decision.verify_samples,
        "verify_confidence": decision.verify_confidence,
    }
    if decision.sampled_risk is not None and decision.sampled_risk_bound is not None:
        out["sampled_risk"] = decision.sampled_risk
        out["sampled_risk_bound"] = float(f"{decision.sampled_risk_bound:.6g}")
    return out


def _monitor_record(
    monitored: MonitoredPolicy, episode: Episode
) -> tuple[dict[str, np.ndarray], dict[str, Any], str]:
    """What a monitored episode records: its file's arrays, its metrics.csv columns
    (``monitor_exits``: states ``t >= 1`` outside the tube; ``handovers``: 0 or 1;
    ``handover_step``) and a note for the progress line."""
    arrays = monitored.arrays(episode.states)
    columns: dict[str, Any] = {
        "monitor_exits": int(arrays["monitor_outside"].sum()),
        "handovers": int(monitored.handed_over),
    }
    backup = monitored.backup
    if isinstance(backup, FilteredPolicy):
        arrays |= {f"monitor_{k}": v for k, v in backup.arrays().items()}
        columns["interventions"] = backup.interventions
    text = ""
    if monitored.events:
        first = monitored.events[0]
        columns["handover_step"] = first.step if monitored.handed_over else ""
        what = {
            "record": "recorded",
            "zero": "zero action from then on",
            "filter": "safety filter from then on",
            "controller": "backup controller from then on",
            "stop": "episode stopped",
        }[first.action]
        text = (
            f", monitor: outside the predicted tube at step {first.step} (d² = "
            f"{first.distance:.3g} > {first.threshold:.3g}), {what}; "
            f"{columns['monitor_exits']} state(s) outside"
        )
    return arrays, columns, text


def _model_type(model: MGPR | None) -> str:
    return f"sparse-{model.num_inducing}" if isinstance(model, SparseMGPR) else "exact"


def load_run(run_dir: Path | str) -> LearningLoop:
    """A :class:`LearningLoop` restored from a run directory's checkpoint (nothing is run and
    nothing in the directory is written, so it may be called while a loop runs in it).

    Example:
        >>> import tempfile
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars", ["horizon=3", "random_rollouts=2", "iterations=0", "threads=1"])
        >>> with tempfile.TemporaryDirectory() as run_dir:
        ...     rows = run_experiment(config, run_dir, progress=lambda message: None)
        ...     loop = load_run(run_dir)
        >>> loop.config == config, len(loop.episodes), loop.rows == rows, loop.model is None
        (True, 2, True, True)
    """
    loop = LearningLoop(RunDirectory(run_dir).read_config(), run_dir, progress=lambda _m: None)
    loop.restore()
    return loop


def _arrays(state: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v.detach().numpy() for k, v in state.items() if v is not None}


def run_experiment(
    config: ExperimentConfig, run_dir: Path | str, *, progress: Progress | None = None
) -> list[dict[str, Any]]:
    """Run an experiment into ``run_dir`` (continuing it if it has a checkpoint).

    Example:
        >>> import os, tempfile
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars", ["horizon=3", "random_rollouts=2", "iterations=0", "threads=1"])
        >>> with tempfile.TemporaryDirectory() as run_dir:
        ...     rows = run_experiment(config, run_dir, progress=lambda message: None)
        ...     files = sorted(os.listdir(run_dir))
        ...     longer = load_experiment("linear-cars", ["horizon=4", "random_rollouts=2", "iterations=0", "threads=1"])
        ...     run_experiment(longer, run_dir)  # a different configuration is refused
        Traceback (most recent call last):
        ...
        safe_pilco.errors.RunDirectoryError: ...: holds a run of 'linear-cars' seed 0 whose horizon is 3, not 4; continue it with `safe-pilco resume ...` or choose another --out
        >>> [(row["episode"], row["kind"], row["steps"]) for row in rows]
        [(0, 'random', 3), (1, 'random', 3)]
        >>> [f for f in files if f.endswith((".toml", ".csv", ".npz"))]
        ['config.toml', 'data.npz', 'metrics.csv']
    """
    return LearningLoop(config, run_dir, progress=progress).run_all()


def resume_experiment(
    run_dir: Path | str, *, progress: Progress | None = None
) -> list[dict[str, Any]]:
    """Continue the run in ``run_dir`` with the configuration saved there.

    Example:
        >>> import tempfile
        >>> from safe_pilco.experiment.config import load_experiment
        >>> config = load_experiment("linear-cars", ["horizon=3", "random_rollouts=2", "iterations=0", "threads=1"])
        >>> with tempfile.TemporaryDirectory() as run_dir:
        ...     rows = run_experiment(config, run_dir, progress=lambda message: None)
        ...     said = []
        ...     again = resume_experiment(run_dir, progress=said.append)  # finished: nothing to do
        >>> again == rows, said[0].endswith("after 2 of 2 episodes")
        (True, True)
    """
    return run_experiment(RunDirectory(run_dir).read_config(), run_dir, progress=progress)
