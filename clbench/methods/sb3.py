"""Any stable-baselines3 algorithm as a continual method: ``sb3:SAC``, ``sb3:TD3``, ``sb3:PPO``, ...

One agent learns the tasks of the sequence in turn, ``steps`` environment steps on each task's
training conditions (an episode starts from one of them at random), with Continual World's
conventions as keys (Wolczyk et al., NeurIPS 2021, sec. 4):

- ``reset_buffer``: empty the replay buffer at each task start (off-policy algorithms; on-policy
  ones refill theirs every rollout);
- ``reset_optimizer``: clear the optimisers' moments at each task start;
- ``heads``: ``shared`` (one output layer for all tasks) or ``per_task``: each task trains its
  own copy of the actor's output layer(s) (started from the previous task's), acts with it when
  handed its id (``--task-aware``), and with the last task's when the protocol infers nothing.
  The critic stays shared.

Every other keyword of the algorithm's constructor that takes a number, a flag or a word is a
``--set`` key under its own name, with SB3's default, checked against the signature (an unknown
key is one line); ``net`` sets ``policy_kwargs={"net_arch": [...]}`` (SB3's sizes by default) and
``noise_std`` adds Gaussian action noise for the off-policy algorithms.  Observations are
zero-padded to the sequence's state dim; the agent acts in [-1, 1]^A and each task scales the
first ``action_dim`` outputs to its control range.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from clbench.errors import ClbenchError
from clbench.methods.base import LearnContext, Method, MethodConfig, SequenceSpec, pad_to
from clbench.registry import register_method
from clbench.seeding import Streams, global_seed
from clbench.tasks.view import TaskView

ALGORITHMS = ("A2C", "DDPG", "PPO", "SAC", "TD3")  # SB3's algorithms for continuous actions
OFF_POLICY = frozenset({"DDPG", "SAC", "TD3"})
# constructor arguments clbench sets itself, or that are no hyper-parameter
_NOT_KEYS = frozenset({
    "self", "policy", "env", "policy_kwargs", "action_noise", "replay_buffer_class", "replay_buffer_kwargs",
    "rollout_buffer_class", "rollout_buffer_kwargs", "tensorboard_log", "verbose", "seed", "device",
    "_init_setup_model", "stats_window_size",
})
# read when the agent is built and never again: one value for the whole sequence
_BUILD_ONLY = ("buffer_size", "optimize_memory_usage", "use_sde", "use_rms_prop", "rms_prop_eps", "n_steps",
               "ent_coef", "target_entropy", "net")
# SB3's default hidden sizes (PPO and A2C: the same sizes for the actor and the critic), and the
# old ddpg's defaults (RL Zoo's Pendulum settings), kept by sb3:DDPG
_DEFAULTS: dict[str, dict[str, Any]] = {
    "A2C": {"net": (64, 64)}, "PPO": {"net": (64, 64)}, "SAC": {"net": (256, 256)}, "TD3": {"net": (400, 300)},
    "DDPG": {"buffer_size": 200000, "learning_starts": 10000, "gamma": 0.98, "noise_std": 0.1, "net": (400, 300)},
}
# bounds of SB3's numeric keywords (any other: 0 to 1e7)
_AT_LEAST_1 = frozenset({"train_freq", "gradient_steps", "batch_size", "n_steps", "n_epochs", "buffer_size",
                         "target_update_interval", "policy_delay"})
_POSITIVE = frozenset({"learning_rate", "tau", "clip_range", "max_grad_norm", "rms_prop_eps"})
_FRACTIONS = frozenset({"gamma", "gae_lambda", "tau"})


def _bounds(name: str) -> dict[str, float]:
    low = {"gt": 0.0} if name in _POSITIVE else {"min": 1} if name in _AT_LEAST_1 else {"min": -1} if name == "sde_sample_freq" else {"min": 0}
    return {**low, "max": 1.0 if name in _FRACTIONS or name == "learning_rate" else 10_000_000}


@dataclass(frozen=True)
class SB3Config(MethodConfig):
    steps: int = field(default=20000, metadata={"min": 1, "max": 10_000_000, "help": "environment steps per task"})
    reset_buffer: bool = field(default=True, metadata={"help": "empty the replay buffer at each task start"})
    reset_optimizer: bool = field(default=False, metadata={"help": "clear the optimisers' moments at each task start"})
    heads: str = field(default="shared", metadata={"choices": ("shared", "per_task"), "help": "one actor output layer, or one per task"})
    net: tuple[int, ...] = field(default=(64, 64), metadata={"min": 1, "max": 4096, "min_len": 1, "help": "actor and critic hidden sizes (SB3's by default)"})
    noise_std: float = field(default=0.0, metadata={"min": 0.0, "max": 2.0, "help": "Gaussian action noise in [-1, 1] units (off-policy)"})


def algorithm_class(algo: str) -> type:
    import stable_baselines3

    return getattr(stable_baselines3, algo)


def sb3_config(algo: str) -> type:
    """``SB3Config`` plus one field per scalar keyword of the algorithm's constructor."""
    params = inspect.signature(algorithm_class(algo).__init__).parameters
    defaults = _DEFAULTS.get(algo, {})
    extra = []
    for name, p in params.items():
        if name in _NOT_KEYS or not isinstance(p.default, (bool, int, float, str)):
            continue
        value = defaults.get(name, p.default)
        meta: dict[str, Any] = {"help": f"stable-baselines3 {algo}'s {name}"}
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            meta.update(_bounds(name))
        extra.append((name, type(value), field(default=value, metadata=meta)))
    hints = typing.get_type_hints(SB3Config)
    base = [(n, hints[n], field(default=v, metadata=SB3Config.__dataclass_fields__[n].metadata))
            for n, v in defaults.items() if n in SB3Config.__dataclass_fields__]
    return dataclasses.make_dataclass(f"SB3{algo}Config", [*extra, *base], bases=(SB3Config,), frozen=True)


class _SpacesEnv(gym.Env):
    """The agent's observation and action spaces, for rebuilding it from a checkpoint; it is
    never stepped (``learn`` gives the agent the task's env first)."""

    def __init__(self, state_dim: int, action_dim: int) -> None:
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (state_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        raise RuntimeError("a rebuilt agent gets its task's env before it steps")

    def step(self, action):
        raise RuntimeError("a rebuilt agent gets its task's env before it steps")


class TaskEnv(_SpacesEnv):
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


def _last_linear(module: nn.Module) -> nn.Linear:
    return [m for m in module.modules() if isinstance(m, nn.Linear)][-1]


class SB3Method(Method):
    """A stable-baselines3 agent trained on each task of the sequence in turn."""

    algo: ClassVar[str] = ""
    Config: ClassVar[type] = SB3Config
    needs = frozenset({"env"})

    def __init__(self, config: Any, spec: SequenceSpec, streams: Streams) -> None:
        super().__init__(config, spec, streams)
        self.build = {k: getattr(config, k) for k in self.build_keys}
        self.model: Any = None
        self.scales: list[tuple[list[float], list[float]]] = []  # per learned task: control lo, hi
        self.heads: list[list[dict[str, torch.Tensor]]] = []  # per learned task (heads=per_task): output layers
        self._loaded_head = -1
        self._keep_buffer = False  # the last task's reset_buffer=false: its buffer goes into checkpoints

    @classmethod
    def check_config(cls, config: Any, task: TaskView) -> None:
        for name in ("ent_coef", "target_entropy"):  # SAC's words: "auto", "auto_<initial value>" or a number
            value = getattr(config, name, None)
            if isinstance(value, str) and not _auto_or_number(value):
                raise ClbenchError(f"method {cls.name} ({task.name}) key {name!r} must be auto, auto_<number> or a number, got {value!r}")

    # -- the agent -------------------------------------------------------------------------
    def _kwargs(self, cfg: Any) -> dict[str, Any]:
        """The constructor's keywords from the config (the old ddpg's ``lr`` is SB3's learning_rate)."""
        names = inspect.signature(algorithm_class(self.algo).__init__).parameters
        kw = {n: getattr(cfg, n) for n in names if n not in _NOT_KEYS and hasattr(cfg, n)}
        if hasattr(cfg, "lr"):
            kw["learning_rate"] = cfg.lr
        if "action_noise" in names:
            kw["action_noise"] = self._noise(cfg)
        kw["policy_kwargs"] = {"net_arch": list(cfg.net)}
        return kw

    def _noise(self, cfg: Any) -> Any:
        if not cfg.noise_std:
            return None
        from stable_baselines3.common.noise import NormalActionNoise

        return NormalActionNoise(np.zeros(self.spec.action_dim), cfg.noise_std * np.ones(self.spec.action_dim))

    def _build(self, env: gym.Env, cfg: Any) -> Any:
        """The SB3 agent; call inside ``global_seed``: SB3 draws its initial weights from torch's
        global generator (and its action noise from numpy's)."""
        from stable_baselines3.common.logger import Logger

        model = algorithm_class(self.algo)("MlpPolicy", env, device="cpu", verbose=0, **self._kwargs(cfg))
        # SB3's default logger makes an empty SB3-<date> folder in the temp dir on every learn();
        # clbench logs through ctx.log, so the agent gets a logger with no outputs.
        model.set_logger(Logger(folder=None, output_formats=[]))
        return model

    def _configure(self, cfg: Any) -> None:
        """This task's hyper-parameters on the existing agent (``KEY@TASK`` values apply)."""
        m = self.model
        for name, value in self._kwargs(cfg).items():
            if name not in self.build_keys and name not in ("policy_kwargs",):
                setattr(m, name, value)
        m._setup_lr_schedule()
        if hasattr(m, "_convert_train_freq"):
            m._convert_train_freq()
        from stable_baselines3.common.utils import FloatSchedule

        for name in ("clip_range", "clip_range_vf"):  # PPO keeps these as schedules
            if isinstance(getattr(m, name, None), (int, float)):
                setattr(m, name, FloatSchedule(getattr(m, name)))

    def _optimizers(self) -> list[torch.optim.Optimizer]:
        names, _ = self.model._get_torch_save_params()
        return [_attr(self.model, n) for n in names if n.endswith("optimizer")]

    def _head_layers(self) -> list[nn.Module]:
        p = self.model.policy
        if self.algo in ("DDPG", "TD3"):
            return [_last_linear(p.actor.mu), _last_linear(p.actor_target.mu)]
        if self.algo == "SAC":
            return [p.actor.mu, p.actor.log_std]
        return [p.action_net]

    def _use_head(self, k: int) -> None:
        if not self.heads or k == self._loaded_head:
            return
        for layer, state in zip(self._head_layers(), self.heads[k]):
            layer.load_state_dict(state)
        self._loaded_head = k

    # -- the method ------------------------------------------------------------------------
    def learn(self, ctx: LearnContext) -> None:
        cfg = ctx.config
        seed = int(ctx.rng.integers(2**31))
        env = TaskEnv(ctx.task, self.spec.state_dim, self.spec.action_dim, np.random.default_rng(seed))
        with global_seed(seed):  # SB3 reads torch's and numpy's global generators
            self._learn(ctx, cfg, env, seed)
        self.scales.append((env.lo.tolist(), env.hi.tolist()))
        self._keep_buffer = not getattr(cfg, "reset_buffer", True)
        if getattr(cfg, "heads", "shared") == "per_task":
            self.heads.append([{k: v.detach().clone() for k, v in layer.state_dict().items()} for layer in self._head_layers()])
            self._loaded_head = len(self.heads) - 1

    def _learn(self, ctx: LearnContext, cfg: Any, env: TaskEnv, seed: int) -> None:
        if self.model is None:
            self.model = self._build(env, cfg)
        else:
            self._use_head(len(self.heads) - 1)  # a new task's head starts from the last one
            self.model.set_env(env)
            self._configure(cfg)
            if getattr(cfg, "reset_buffer", True) and hasattr(self.model, "replay_buffer"):
                self.model.replay_buffer.reset()  # no replay of earlier tasks
            if getattr(cfg, "reset_optimizer", False):
                for opt in self._optimizers():
                    opt.state.clear()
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
        k = min(max(task_id, 0), len(self.scales) - 1)
        self._use_head(min(k, len(self.heads) - 1))
        a = self.model.policy._predict(torch.as_tensor(obs, dtype=torch.float32), deterministic=True).double().numpy()
        lo, hi = (np.asarray(v) for v in self.scales[k])
        out = np.zeros((n, self.spec.action_dim))
        d = lo.size
        out[:, :d] = lo + (np.clip(a[:, :d], -1, 1) + 1.0) * 0.5 * (hi - lo)
        return out

    def state_dict(self) -> dict[str, Any]:
        if self.model is None:
            return {"scales": [], "params": None}
        self._use_head(len(self.heads) - 1)
        names, variables = self.model._get_torch_save_params()
        state: dict[str, Any] = {
            "scales": [list(map(list, s)) for s in self.scales],
            "params": {n: _attr(self.model, n).state_dict() for n in names},
            "variables": {n: _attr(self.model, n).detach().clone() for n in variables},
            "n_updates": int(self.model._n_updates),
            "heads": self.heads,
        }
        if hasattr(self.model, "replay_buffer") and self._keep_buffer:  # the next task replays it
            state["buffer"] = _buffer_state(self.model.replay_buffer)
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.scales = [(list(lo), list(hi)) for lo, hi in state["scales"]]
        if state.get("params", state.get("policy")) is None:  # no agent yet (the old ddpg's "policy": None)
            return
        # rebuild the agent on the spaces alone (they depend on no task); learn() sets the task's
        # env and hyper-parameters as usual
        with global_seed(0):  # initial weights, overwritten next
            self.model = self._build(_SpacesEnv(self.spec.state_dim, self.spec.action_dim), self._build_config())
        if "params" not in state:  # a checkpoint of the old ddpg
            state = {**state, "params": {"policy": state["policy"], "actor.optimizer": state["actor_opt"],
                                         "critic.optimizer": state["critic_opt"]}, "variables": {}}
        for name, sd in state["params"].items():
            _attr(self.model, name).load_state_dict(sd)
        for name, value in state["variables"].items():
            with torch.no_grad():
                _attr(self.model, name).copy_(value)
        self.model._n_updates = int(state["n_updates"])
        self.heads = [list(h) for h in state.get("heads", [])]
        self._loaded_head = len(self.heads) - 1
        self._keep_buffer = "buffer" in state
        if self._keep_buffer:
            _load_buffer(self.model.replay_buffer, state["buffer"])

    def _build_config(self) -> Any:
        """A config with the run's build-time values (the rest is set per task by learn)."""
        return dataclasses.replace(self.Config(), **self.build)


def _auto_or_number(word: str) -> bool:
    rest = word[len("auto"):].removeprefix("_") if word.startswith("auto") else word
    if not rest:
        return word == "auto"
    try:
        float(rest)
    except ValueError:
        return False
    return True


def _attr(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _buffer_state(buffer: Any) -> dict[str, Any]:
    """The filled part of a replay buffer, as tensors (checkpoints hold plain data only)."""
    size = buffer.size()
    return {"pos": int(buffer.pos), "full": bool(buffer.full),
            **{f: torch.from_numpy(np.array(getattr(buffer, f)[:size])) for f in _BUFFER_FIELDS if getattr(buffer, f, None) is not None}}


def _load_buffer(buffer: Any, state: dict[str, Any]) -> None:
    for f in _BUFFER_FIELDS:
        if f in state:
            getattr(buffer, f)[: len(state[f])] = state[f].numpy()
    buffer.pos, buffer.full = state["pos"], state["full"]


def _register(algo: str) -> type:
    config = sb3_config(algo)
    build = tuple(k for k in _BUILD_ONLY if k in config.__dataclass_fields__)
    cls = type(f"SB3{algo}", (SB3Method,), {"algo": algo, "Config": config, "build_keys": build, "__module__": __name__,
                                             "__doc__": f"stable-baselines3 {algo} trained on each task in turn."})
    return register_method(f"sb3:{algo}", description=f"stable-baselines3 {algo} on each task in turn, Continual World's keys "
                                                     "(reset_buffer, reset_optimizer, heads)")(cls)


for _algo in ALGORITHMS:
    _register(_algo)
