"""DDPG (stable-baselines3) trained on the tasks of a sequence in turn, without replay.

One agent learns every task: at each task start the replay buffer is emptied (no replay of
earlier tasks — that is what makes it a continual baseline), the environment is switched to
the new task's training conditions, and training runs for ``steps`` environment steps.
Defaults follow the RL Zoo's Pendulum settings (gamma 0.98, buffer 200000, learning_starts
10000, Gaussian action noise 0.1, train_freq 1, gradient_steps 1, lr 1e-3, net [400, 300],
20000 steps).  Observations are zero-padded to the sequence's state dim; the agent acts in
[-1, 1]^A and each task scales the first ``action_dim`` outputs to its own control range.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from clbench.methods.base import LearnContext, Method, MethodConfig, SequenceSpec, pad_to
from clbench.registry import register_method
from clbench.seeding import Streams, global_seed


@dataclass(frozen=True)
class DDPGConfig(MethodConfig):
    steps: int = field(default=20000, metadata={"min": 1, "max": 10_000_000, "help": "environment steps per task"})
    learning_starts: int = field(default=10000, metadata={"min": 0, "max": 10_000_000, "help": "random steps before learning, per task"})
    buffer_size: int = field(default=200000, metadata={"min": 1, "max": 10_000_000})
    batch_size: int = field(default=256, metadata={"min": 1, "max": 1_000_000})
    gamma: float = field(default=0.98, metadata={"min": 0.0, "max": 1.0})
    tau: float = field(default=0.005, metadata={"gt": 0.0, "max": 1.0})
    lr: float = field(default=1e-3, metadata={"gt": 0.0, "max": 1.0})
    noise_std: float = field(default=0.1, metadata={"min": 0.0, "max": 2.0, "help": "Gaussian action noise (in [-1, 1] units)"})
    net: tuple[int, ...] = field(default=(400, 300), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "actor and critic hidden sizes"})
    train_freq: int = field(default=1, metadata={"min": 1, "max": 100_000})
    gradient_steps: int = field(default=1, metadata={"min": 1, "max": 10_000})


class _SpacesEnv(gym.Env):
    """The agent's observation and action spaces, for rebuilding it from a checkpoint; it is
    never stepped (``learn`` gives the agent the task's env first)."""

    def __init__(self, state_dim: int, action_dim: int) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raise RuntimeError("a rebuilt DDPG agent gets its task's env before it steps")

    def step(self, action):
        raise RuntimeError("a rebuilt DDPG agent gets its task's env before it steps")


class _TaskEnv(_SpacesEnv):
    """A task's training conditions as one env: padded observations, actions in [-1, 1]."""

    def __init__(self, task: Any, state_dim: int, action_dim: int, rng: np.random.Generator) -> None:
        self.task = task
        self.conditions = task.train_conditions()
        self.envs = [task.make_env(c) for c in self.conditions]
        self.rng = rng
        self.state_dim, self.action_dim = state_dim, action_dim
        super().__init__(state_dim, action_dim)
        space = self.envs[0].action_space
        self.lo, self.hi = space.low.astype(np.float64), space.high.astype(np.float64)
        self.current = self.envs[0]

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        gym.Env.reset(self, seed=seed)
        self.current = self.envs[int(self.rng.integers(len(self.envs)))]
        obs, info = self.current.reset()
        return pad_to(obs, self.state_dim).astype(np.float32), info

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)[: self.task.action_dim]
        u = self.lo + (np.clip(a, -1, 1) + 1.0) * 0.5 * (self.hi - self.lo)
        obs, reward, terminated, truncated, info = self.current.step(u)
        return pad_to(obs, self.state_dim).astype(np.float32), float(reward), terminated, truncated, info


@register_method("ddpg", description="stable-baselines3 DDPG trained on each task in turn (replay buffer emptied per task)")
class DDPG(Method):
    """SB3's DDPG on the tasks of the sequence in turn, with no replay of earlier tasks."""

    Config = DDPGConfig
    needs = frozenset({"env"})

    build_keys = ("net", "buffer_size")  # the agent's networks and replay buffer; the rest is set per task

    def __init__(self, config: DDPGConfig, spec: SequenceSpec, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.net, self.buffer_size = tuple(config.net), config.buffer_size
        self.model: Any = None
        self.scales: list[tuple[list[float], list[float]]] = []  # per learned task: control lo, hi

    def _noise(self, cfg: DDPGConfig) -> Any:
        from stable_baselines3.common.noise import NormalActionNoise

        return NormalActionNoise(np.zeros(self.spec.action_dim), cfg.noise_std * np.ones(self.spec.action_dim))

    def _build(self, env: gym.Env, cfg: DDPGConfig) -> Any:
        """The SB3 agent; call inside ``global_seed``: SB3 draws its initial weights from torch's
        global generator (and its action noise from numpy's)."""
        from stable_baselines3 import DDPG as SB3DDPG
        from stable_baselines3.common.logger import Logger

        model = SB3DDPG(
            "MlpPolicy", env, learning_rate=cfg.lr, buffer_size=self.buffer_size, learning_starts=cfg.learning_starts,
            batch_size=cfg.batch_size, tau=cfg.tau, gamma=cfg.gamma, train_freq=cfg.train_freq,
            gradient_steps=cfg.gradient_steps, action_noise=self._noise(cfg), policy_kwargs={"net_arch": list(self.net)},
            device="cpu", verbose=0,
        )
        # SB3's default logger makes an empty SB3-<date> folder in the temp dir on every learn();
        # clbench logs through ctx.log, so the agent gets a logger with no outputs.
        model.set_logger(Logger(folder=None, output_formats=[]))
        return model

    def _configure(self, cfg: DDPGConfig) -> None:
        """This task's hyper-parameters on the existing agent (``KEY@TASK`` values apply)."""
        m = self.model
        m.learning_rate = cfg.lr
        m._setup_lr_schedule()
        m.learning_starts, m.batch_size, m.tau, m.gamma = cfg.learning_starts, cfg.batch_size, cfg.tau, cfg.gamma
        m.gradient_steps, m.train_freq = cfg.gradient_steps, cfg.train_freq
        m._convert_train_freq()
        m.action_noise = self._noise(cfg)

    def learn(self, ctx: LearnContext) -> None:
        cfg: DDPGConfig = ctx.config
        seed = int(ctx.rng.integers(2**31))
        env = _TaskEnv(ctx.task, self.spec.state_dim, self.spec.action_dim, np.random.default_rng(seed))
        with global_seed(seed):  # SB3 reads torch's and numpy's global generators
            self._learn(ctx, cfg, env, seed)
        self.scales.append((env.lo.tolist(), env.hi.tolist()))

    def _learn(self, ctx: LearnContext, cfg: DDPGConfig, env: _TaskEnv, seed: int) -> None:
        if self.model is None:
            self.model = self._build(env, cfg)
        else:
            self.model.set_env(env)
            self._configure(cfg)
            self.model.replay_buffer.reset()  # no replay of earlier tasks
        self.model.action_space.seed(seed)  # the random steps before learning starts
        from stable_baselines3.common.callbacks import BaseCallback

        outer = ctx

        class _Progress(BaseCallback):
            def _on_step(self) -> bool:
                if self.n_calls % 100 == 0 or self.n_calls == cfg.steps:
                    outer.progress(min(self.n_calls, cfg.steps), cfg.steps)
                return True

            def _on_rollout_end(self) -> None:
                ep = self.model.ep_info_buffer
                if ep:
                    outer.log("train/episode_return", float(ep[-1]["r"]), self.num_timesteps)

        self.model.learn(total_timesteps=cfg.steps, reset_num_timesteps=True, callback=_Progress(), progress_bar=False)

    @torch.no_grad()
    def act(self, obs: np.ndarray, task_id: int) -> np.ndarray:
        n = obs.shape[0]
        if self.model is None:
            return np.zeros((n, self.spec.action_dim))
        a = self.model.actor(torch.as_tensor(obs, dtype=torch.float32)).double().numpy()
        lo, hi = (np.asarray(v) for v in self.scales[min(max(task_id, 0), len(self.scales) - 1)])
        out = np.zeros((n, self.spec.action_dim))
        d = lo.size
        out[:, :d] = lo + (np.clip(a[:, :d], -1, 1) + 1.0) * 0.5 * (hi - lo)
        return out

    def state_dict(self) -> dict[str, Any]:
        if self.model is None:
            return {"scales": [], "policy": None}
        return {
            "scales": [list(map(list, s)) for s in self.scales],
            "policy": self.model.policy.state_dict(),
            "actor_opt": self.model.actor.optimizer.state_dict(),
            "critic_opt": self.model.critic.optimizer.state_dict(),
            "n_updates": int(self.model._n_updates),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.scales = [(list(lo), list(hi)) for lo, hi in state["scales"]]
        if state["policy"] is None:
            return
        # rebuild the agent on the spaces alone (they depend on no task); learn() sets the task's
        # env and hyper-parameters as usual
        with global_seed(0):  # initial weights, overwritten next
            self.model = self._build(_SpacesEnv(self.spec.state_dim, self.spec.action_dim), DDPGConfig())
        self.model.policy.load_state_dict(state["policy"])
        self.model.actor.optimizer.load_state_dict(state["actor_opt"])
        self.model.critic.optimizer.load_state_dict(state["critic_opt"])
        self.model._n_updates = int(state["n_updates"])
