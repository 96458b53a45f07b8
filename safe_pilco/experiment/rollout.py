"""Interacting with an environment: episodes, policies and GP training pairs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch

from ..policy.controllers import Controller
from ..policy.features import StateFeatures
from ..transforms import StateNormalizer

Policy = Callable[[np.ndarray], np.ndarray]


class EndEpisode(Exception):
    """Raised by a policy to end the episode at the state it was given, before acting there
    (:func:`rollout` records the episode up to that state)."""


@dataclass
class Episode:
    """One episode at the decision times ``t = 0..T`` (``T`` may be shorter on termination).

    Attributes:
        states: ``(T+1, D)`` observed states.
        actions: ``(T, F)`` applied actions (after the environment's clipping).
        rewards: ``(T,)`` environment rewards, summed over the ``subs`` repeats of each action.
        constraint_values: ``(T, K)`` largest ``g(x)`` over the repeats of each action (``<= 0``
            safe), or ``None`` when the environment reports no constraints.
        violations: ``(T,)`` whether any constraint was violated during that decision interval.
        terminated: the environment signalled termination (e.g. goal reached, or a fall).
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    constraint_values: np.ndarray | None
    violations: np.ndarray
    terminated: bool

    @property
    def length(self) -> int:
        return self.actions.shape[0]

    def to_arrays(self) -> dict[str, np.ndarray]:
        out = {
            "states": self.states,
            "actions": self.actions,
            "rewards": self.rewards,
            "violations": self.violations,
            "terminated": np.array(self.terminated),
        }
        if self.constraint_values is not None:
            out["constraint_values"] = self.constraint_values
        return out

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Episode:
        return cls(
            states=np.asarray(arrays["states"], dtype=np.float64),
            actions=np.asarray(arrays["actions"], dtype=np.float64),
            rewards=np.asarray(arrays["rewards"], dtype=np.float64),
            constraint_values=(
                np.asarray(arrays["constraint_values"], dtype=np.float64)
                if "constraint_values" in arrays
                else None
            ),
            violations=np.asarray(arrays["violations"], dtype=bool),
            terminated=bool(arrays["terminated"]),
        )


def rollout(
    env: gym.Env,
    policy: Policy,
    horizon: int,
    *,
    subs: int = 1,
    seed: int | None = None,
    options: dict | None = None,
) -> Episode:
    """Run ``policy`` for ``horizon`` decisions, each action held for ``subs`` environment steps.

    Args:
        env: a gymnasium environment whose observation is the state.
        policy: maps a state ``(D,)`` to an action ``(F,)``.
        horizon: number of decisions ``T``.
        subs: action repeat (the state is recorded every ``subs`` steps).
        seed, options: passed to ``env.reset``.

    A policy that raises :class:`EndEpisode` ends the episode at the state it was given.
    """
    if horizon < 1 or subs < 1:
        raise ValueError(f"horizon, subs: expected >= 1, got {horizon}, {subs}")
    obs, _ = env.reset(seed=seed, options=options)
    states = [np.asarray(obs, dtype=np.float64).copy()]
    actions, rewards, g_values, violations = [], [], [], []
    terminated = False
    for _ in range(horizon):
        try:
            action = np.asarray(policy(states[-1]), dtype=np.float64).reshape(-1)
        except EndEpisode:
            break
        reward, worst_g, violated, applied = 0.0, None, False, action
        for _ in range(subs):
            obs, r, terminated, truncated, info = env.step(action)
            reward += float(r)
            applied = np.asarray(info.get("applied_action", action), dtype=np.float64).reshape(-1)
            if "constraint_values" in info:
                g = np.asarray(info["constraint_values"], dtype=np.float64).reshape(-1)
                worst_g = g if worst_g is None else np.maximum(worst_g, g)
            violated = violated or bool(info.get("violation", False))
            if terminated or truncated:
                break
        states.append(np.asarray(obs, dtype=np.float64).copy())
        actions.append(np.clip(applied, env.action_space.low, env.action_space.high))
        rewards.append(reward)
        violations.append(violated)
        if worst_g is not None:
            g_values.append(worst_g)
        if terminated or truncated:
            break
    return Episode(
        states=np.stack(states),
        actions=np.stack(actions) if actions else np.zeros((0, *env.action_space.shape)),
        rewards=np.asarray(rewards),
        constraint_values=(
            np.stack(g_values) if g_values and len(g_values) == len(actions) else None
        ),
        violations=np.asarray(violations, dtype=bool),
        terminated=bool(terminated),
    )


def random_policy(action_space: gym.spaces.Box, rng: np.random.Generator) -> Policy:
    """Actions drawn uniformly from the (bounded) action space."""
    low, high = np.asarray(action_space.low, float), np.asarray(action_space.high, float)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError("action_space: a random policy needs finite action bounds")
    return lambda _state: rng.uniform(low, high)


def controller_policy(
    controller: Controller, normalizer: StateNormalizer, features: StateFeatures
) -> Policy:
    """The applied action of ``controller`` at a raw state (normalised, then featurised)."""

    def act(state: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            z = normalizer.normalize(torch.as_tensor(state, dtype=torch.float64))
            return controller(features.policy_input(z)).numpy()

    return act


def training_pairs(
    episodes: list[Episode], normalizer: StateNormalizer, features: StateFeatures
) -> tuple[torch.Tensor, torch.Tensor]:
    """GP data from episodes: inputs ``[φ(z_t)[model_dims], u_t]``, targets ``z_{t+1} - z_t``.

    ``z`` are the normalised states. Returns ``X: (N, E)``, ``Y: (N, D)`` in float64.
    """
    xs, ys = [], []
    for ep in episodes:
        z = normalizer.normalize(torch.as_tensor(ep.states, dtype=torch.float64))
        u = torch.as_tensor(ep.actions, dtype=torch.float64)
        xs.append(features.model_input(z[:-1], u))
        ys.append(z[1:] - z[:-1])
    return torch.cat(xs), torch.cat(ys)
