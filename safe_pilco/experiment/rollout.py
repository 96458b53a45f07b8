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
    (:func:`rollout` records the episode up to that state).

    Example:
        >>> import gymnasium as gym, numpy as np, safe_pilco_envs
        >>> def stop_at_two(state, seen=[]):
        ...     seen.append(state)
        ...     if len(seen) > 2:
        ...         raise EndEpisode  # before acting at the third state
        ...     return np.zeros(1)
        >>> ep = rollout(gym.make("SafePilco/LinearCars-v0"), stop_at_two, horizon=5, seed=0)
        >>> ep.length, ep.states.shape  # two actions, the states before and after each
        (2, (3, 4))
    """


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

    Example:
        >>> import numpy as np
        >>> ep = Episode(states=np.zeros((3, 2)), actions=np.ones((2, 1)), rewards=np.zeros(2),
        ...              constraint_values=None, violations=np.zeros(2, bool), terminated=False)
        >>> ep.length, sorted(ep.to_arrays())  # no constraint_values stored when there are none
        (2, ['actions', 'rewards', 'states', 'terminated', 'violations'])
        >>> back = Episode.from_arrays(ep.to_arrays())
        >>> np.array_equal(back.actions, ep.actions), back.constraint_values, back.terminated
        (True, None, False)
    """

    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    constraint_values: np.ndarray | None
    violations: np.ndarray
    terminated: bool

    @property
    def length(self) -> int:
        """The number of decisions ``T`` (rows of ``actions``; ``states`` has ``T + 1``).

        Example:
            >>> import numpy as np
            >>> Episode(np.zeros((4, 1)), np.zeros((3, 1)), np.zeros(3), None, np.zeros(3, bool), True).length
            3
        """
        return self.actions.shape[0]

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The episode as named arrays (for ``numpy.savez``): ``states``, ``actions``, ``rewards``,
        ``violations``, ``terminated`` (a 0-d bool array) and, when present, ``constraint_values``;
        :meth:`from_arrays` reads them back.

        Example:
            >>> import numpy as np
            >>> ep = Episode(np.zeros((2, 1)), np.zeros((1, 1)), np.zeros(1), np.array([[-1.0]]),
            ...              np.zeros(1, bool), True)
            >>> arrays = ep.to_arrays()
            >>> sorted(arrays), arrays["terminated"].shape
            (['actions', 'constraint_values', 'rewards', 'states', 'terminated', 'violations'], ())
        """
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
        """The episode of :meth:`to_arrays`' named arrays (float64 states, actions, rewards and
        constraint values, bool violations; a missing ``constraint_values`` reads as ``None``).

        Example:
            >>> import numpy as np, tempfile, os
            >>> ep = Episode(np.zeros((2, 1)), np.ones((1, 1)), np.ones(1), None, np.ones(1, bool), False)
            >>> with tempfile.TemporaryDirectory() as tmp:
            ...     np.savez(os.path.join(tmp, "ep.npz"), **ep.to_arrays())
            ...     with np.load(os.path.join(tmp, "ep.npz")) as data:
            ...         back = Episode.from_arrays(dict(data))
            >>> back.actions.tolist(), back.violations.tolist(), back.constraint_values, back.terminated
            ([[1.0]], [True], None, False)
        """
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

    Example:
        >>> import gymnasium as gym, numpy as np, safe_pilco_envs
        >>> env = gym.make("SafePilco/LinearCars-v0")  # D = 4 states, F = 1 action in [-0.4, 0.4]
        >>> ep = rollout(env, lambda state: np.array([9.0]), horizon=3, seed=0)
        >>> ep.states.shape, ep.actions.tolist()  # the recorded actions are the clipped ones
        ((4, 4), [[0.4], [0.4], [0.4]])
        >>> ep.rewards.shape, ep.constraint_values.shape, ep.violations.tolist()
        ((3,), (3, 1), [False, False, False])
        >>> rollout(env, lambda state: np.zeros(1), horizon=0)
        Traceback (most recent call last):
        ...
        ValueError: horizon, subs: expected >= 1, got 0, 1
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
    """Actions drawn uniformly from the (bounded) action space.

    Example:
        >>> import gymnasium as gym, numpy as np
        >>> policy = random_policy(gym.spaces.Box(-0.5, 0.5, (2,)), np.random.default_rng(0))
        >>> actions = np.stack([policy(None) for _ in range(100)])
        >>> actions.shape, bool((np.abs(actions) <= 0.5).all())
        ((100, 2), True)
        >>> random_policy(gym.spaces.Box(-np.inf, np.inf, (1,)), np.random.default_rng(0))
        Traceback (most recent call last):
        ...
        ValueError: action_space: a random policy needs finite action bounds
    """
    low, high = np.asarray(action_space.low, float), np.asarray(action_space.high, float)
    if not (np.isfinite(low).all() and np.isfinite(high).all()):
        raise ValueError("action_space: a random policy needs finite action bounds")
    return lambda _state: rng.uniform(low, high)


def controller_policy(
    controller: Controller, normalizer: StateNormalizer, features: StateFeatures
) -> Policy:
    """The applied action of ``controller`` at a raw state (normalised, then featurised).

    Example:
        >>> import numpy as np
        >>> from safe_pilco.policy.controllers import LinearController
        >>> from safe_pilco.policy.features import StateFeatures
        >>> from safe_pilco.transforms import StateNormalizer
        >>> ctrl = LinearController(2, 1, weight=[[1.0, 0.0]], bias=[0.5])  # u = z_0 + 0.5, no squash
        >>> act = controller_policy(ctrl, StateNormalizer([1.0, 0.0], [2.0, 1.0]), StateFeatures.identity(2))
        >>> act(np.array([5.0, 3.0])).tolist()  # z_0 = (5 - 1) / 2 = 2
        [2.5]
    """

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

    Example:
        >>> import numpy as np
        >>> from safe_pilco.policy.features import StateFeatures
        >>> from safe_pilco.transforms import StateNormalizer
        >>> ep = Episode(np.array([[0.0], [1.0], [3.0]]), np.array([[0.5], [-0.5]]), np.zeros(2), None,
        ...              np.zeros(2, bool), False)
        >>> X, Y = training_pairs([ep], StateNormalizer([0.0], [2.0]), StateFeatures.identity(1))
        >>> X.tolist(), Y.tolist()  # [z_t, u_t] and z_{t+1} - z_t with z = x / 2
        ([[0.0, 0.5], [0.5, -0.5]], [[0.5], [1.0]])
    """
    xs, ys = [], []
    for ep in episodes:
        z = normalizer.normalize(torch.as_tensor(ep.states, dtype=torch.float64))
        u = torch.as_tensor(ep.actions, dtype=torch.float64)
        xs.append(features.model_input(z[:-1], u))
        ys.append(z[1:] - z[:-1])
    return torch.cat(xs), torch.cat(ys)
