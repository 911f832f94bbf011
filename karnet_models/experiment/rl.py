"""`karnet train rl`: DDPG or TD3 (Stable-Baselines3) on the frozen KARNet, as the paper's last experiment.

The environment is the closed loop (`closed_loop.rl_env.DriveEnv`): the frozen KARNet's features in,
waypoints out through the PID, the paper's reward. The actor starts where imitation left it: SB3's
actor regresses onto the imitation-trained waypoint network (`--init`): its actions (scaled to [-1, 1],
for the route's command) on every train window of its dataset and on the `imitation_steps` states it
drives to in the environment, whose transitions are the replay buffer's first ones; then the critic learns alone for
`critic_warmup` steps (the actor's parameters take no gradient) before both learn. SB3 chooses random actions
before `learning_starts`; that is 0 here, so exploration is the actor plus Gaussian noise from the start.
With `residual` > 0 the agent's action is a correction of the waypoint network's instead (at most
`residual` in the [-1, 1] action units, half that share of each component's range)
(`rl_env.ResidualAction`): the actor starts at a zero correction (no regression needed), the replay
buffer's first transitions are the waypoint network's drives, and "before" is the zero correction.

OUT holds model.zip (the agent), last.zip + replay.pkl + env_rng.json (what `--resume` continues from:
the agent, its replay buffer, and where the draw of training episodes stood; the episode under way at the
checkpoint is not resumed, the next one is drawn), agent.json (algo, residual, reward scale, n-steps, noise,
learning rate, batch size: a resume with others is refused), monitor.csv
(each training episode's reward, length and reward terms), tb/ (TensorBoard, when installed) and
rl.json: the config, the evaluation of the imitation policy ("before") and of the agent ("after") on
held-out episodes (eval-drive's seeds, checked disjoint from the dataset's), with intervals.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from karnet_data.config import to_dict
from karnet_data.files import write_text_atomically
from karnet_data.format.dataset import open_dataset
from karnet_data.stages.targets import Command
from karnet_models.driving.policy import WaypointPolicy
from karnet_models.driving.waypoints import WaypointNet
from karnet_models.errors import RunError
from karnet_models.experiment.closed_loop.environment import DriveConfig
from karnet_models.experiment.closed_loop.episodes import (
    check_disjoint,
    dataset_camera,
    episode_seeds,
    train_seeds,
)
from karnet_models.experiment.closed_loop.rl_env import (
    CORRECTED,
    SUM_KEYS,
    TERMS,
    DriveEnv,
    HandoverNotReached,
    ResidualAction,
    Vector,
    imitation_action,
    policy_features,
    unscaled_action,
)
from karnet_models.experiment.profiles import Algo, RlConfig
from karnet_models.experiment.stats import drive_intervals, mean_interval
from karnet_models.training.config import RunConfig
from karnet_models.training.loop import resolve_device
from karnet_models.training.waypoints import load_waypoint_net, split_set
from karnet_models.windows import FrameIndex

log = logging.getLogger(__name__)

RESULTS_FILE = "rl.json"
ENV_RNG_FILE = "env_rng.json"  # the training episodes' generator at the last checkpoint
AGENT_FILE = "agent.json"  # what the checkpoint's actions and replay buffer mean: a resume must match
# SB3's load brings back the agent's noise, learning rate and batch size: a resume cannot change them
AGENT_KEYS = (
    "algo",
    "residual",
    "residual_on",
    "reward_scale",
    "n_steps",
    "noise_sigma",
    "learning_rate",
    "batch_size",
)
FLAGS = {"learning_rate": "--lr"}  # the CLI's names where they are not the field's
Progress = Callable[[int, int], None]  # (step, total)
GAMMA = 0.99  # the agent's discount (SB3's default), the n-step buffer's too


def train_rl(
    config: RlConfig,
    init: Path,
    out: Path,
    *,
    drive: DriveConfig,
    device: str = "auto",
    resume: bool = False,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Imitation, critic warm-up, RL; then both policies on the held-out episodes. rl.json's data."""
    net, run_config = load_waypoint_net(init)
    imitation = WaypointPolicy(net, run_config.data.normaliser, name="imitation")
    ds = open_dataset(run_config.data.path)
    drive = dataset_camera(drive, ds)
    evaluation = episode_seeds(config.eval_seed, config.eval_episodes)
    check_disjoint(evaluation, train_seeds(ds))
    out.mkdir(parents=True, exist_ok=True)
    env = DriveEnv(policy_features(imitation), net.config.in_features, drive)  # imitation, evaluation
    agent_env = _agent_env(env, net, config)  # what the agent's actions drive
    resuming = resume and (out / "last.zip").is_file()
    draws = _recorded_draws(out / ENV_RNG_FILE, config) if resuming else None  # before any worker starts
    if resuming:
        _check_agent(out / AGENT_FILE, config)
    training = _training_env(config, agent_env, init, drive, out / "monitor.csv", resume=resuming)
    torch_device = resolve_device(device)  # the training stages' rule for --device
    try:
        if resuming:
            model = _algo(config.algo).load(out / "last.zip", env=training, device=torch_device)
            model.load_replay_buffer(out / "replay.pkl")
            _cut_at_checkpoint(model.replay_buffer)
            if draws is not None:  # at learn's first reset, after the seed SB3's load gives it
                _restore_rngs(training, env, config, draws)
        else:
            model = _agent(config, training, out, torch_device)
            if isinstance(agent_env, ResidualAction):
                _start_residual(model, agent_env, config)
            else:
                _imitate(model, env, imitation, config, _dataset_pairs(net, run_config, out))
        model.learn(  # a resumed run learns what is left of `steps` (SB3 adds the steps already done)
            total_timesteps=max(config.steps - model.num_timesteps, 0) if resuming else config.steps,
            callback=_callbacks(config, out, lambda: _rngs(training, env, config), progress),
            reset_num_timesteps=not resuming, tb_log_name="rl",
        )  # fmt: skip
    finally:
        if config.envs > 1:
            training.close()  # the worker processes
    model.save(out / "model.zip")
    if isinstance(agent_env, ResidualAction):  # the imitation start: the zero correction, the same path
        zero = agent_env.zero()
        before = evaluate(agent_env, lambda _: zero, evaluation)
    else:
        before = evaluate(env, lambda _: unscaled_action(*imitation.plan(env.observation)), evaluation)
    after = evaluate(agent_env, lambda obs: model.predict(obs, deterministic=True)[0], evaluation)
    env.close()
    results = {
        "config": to_dict(config), "init": str(init), "drive": to_dict(drive), "eval_seeds": evaluation,
        "dataset": {"path": run_config.data.path, "version_id": ds.version_id},
        "before": before, "after": after, "route_completion_before_mean": before["route_completion_mean"],
        "versions": {"torch": torch.__version__, "stable_baselines3": _sb3_version()},
    }  # fmt: skip
    write_text_atomically(out / RESULTS_FILE, json.dumps(results, indent=1, sort_keys=True) + "\n")
    return results


def _worker_env(init: Path, drive: DriveConfig, config: RlConfig) -> DriveEnv | ResidualAction:
    """A training environment in a process of its own, on the frozen KARNet of `init` loaded there."""
    torch.set_num_threads(1)  # one core per environment
    net, run_config = load_waypoint_net(init)
    features = policy_features(WaypointPolicy(net, run_config.data.normaliser, name="imitation"))
    return _agent_env(DriveEnv(features, net.config.in_features, drive), net, config)


def _agent_env(env: DriveEnv, net: WaypointNet, config: RlConfig) -> DriveEnv | ResidualAction:
    """`env`, or where `config.residual` > 0 `env` driven by corrections of the waypoint network."""
    if config.residual == 0:
        return env
    return ResidualAction(env, imitation_action(net), config.residual, CORRECTED[config.residual_on])


def _training_env(
    config: RlConfig,
    env: DriveEnv | ResidualAction,
    init: Path,
    drive: DriveConfig,
    monitor: Path,
    *,
    resume: bool,
) -> Any:
    """What the agent learns in: `env` itself under a Monitor, or `config.envs` environments side by
    side (SubprocVecEnv) under a VecMonitor, both writing each episode's reward and terms to `monitor`
    (appended to on resume)."""
    from stable_baselines3.common.monitor import Monitor, ResultsWriter

    if config.envs == 1:
        return Monitor(env, str(monitor), info_keywords=SUM_KEYS, override_existing=not resume)
    from stable_baselines3.common.vec_env import SubprocVecEnv, VecMonitor

    vec = VecMonitor(
        SubprocVecEnv([functools.partial(_worker_env, init, drive, config)] * config.envs),
        info_keywords=SUM_KEYS,
    )
    # VecMonitor's own writer would truncate monitor.csv on resume
    header: dict[str, float | str] = {"t_start": vec.t_start, "env_id": "DriveEnv"}
    vec.results_writer = ResultsWriter(
        str(monitor), header=header, extra_keys=SUM_KEYS, override_existing=not resume
    )
    return vec


def _rngs(training: Any, env: DriveEnv, config: RlConfig) -> list[dict[str, Any]]:
    """Where each training environment's draw of episodes stands (JSON-ready)."""
    return [env.rng_state()] if config.envs == 1 else list(training.env_method("rng_state"))


def _recorded_draws(path: Path, config: RlConfig) -> list[dict[str, Any]] | None:
    """The checkpoint's draws of episodes, one per training environment (None: no file); refused in one
    line where their count is not `config.envs`."""
    if not path.is_file():
        return None
    recorded = json.loads(path.read_text())
    states = recorded if isinstance(recorded, list) else [recorded]  # one env's state: before --envs
    if len(states) != config.envs:
        raise RunError(f"{path} holds {len(states)} environments' draws; resume with --envs {len(states)}")
    return states


def _agent_json(config: RlConfig) -> str:
    return json.dumps({key: getattr(config, key) for key in AGENT_KEYS}, sort_keys=True) + "\n"


def _check_agent(path: Path, config: RlConfig) -> None:
    """Refuse in one line a resume whose --algo, --residual, --residual-on, --reward-scale or --n-steps
    differ from the checkpoint's (its actor's output and its replay buffer's rewards mean what they were
    trained as), or whose --noise-sigma, --lr or --batch-size do (the checkpoint's would be used, and
    rl.json would say otherwise). agent.json is written with every checkpoint, so it always describes
    last.zip."""
    # a checkpoint from before agent.json (or before a key was in it) was made with the defaults
    recorded: dict[str, Any] = {key: getattr(RlConfig(), key) for key in AGENT_KEYS}
    if path.is_file():
        recorded |= json.loads(path.read_text())
    for key in AGENT_KEYS:
        if recorded.get(key) != getattr(config, key):
            flag = FLAGS.get(key, "--" + key.replace("_", "-"))
            raise RunError(f"{path.parent} was trained with {flag} {recorded.get(key)}; resume with the same")


def _restore_rngs(training: Any, env: DriveEnv, config: RlConfig, states: list[dict[str, Any]]) -> None:
    if config.envs == 1:
        env.restore_rng(states[0])
        return
    for i, state in enumerate(states):
        training.env_method("restore_rng", state, indices=[i])


def evaluate(env: DriveEnv | ResidualAction, act: Callable[[Any], Any], seeds: list[int]) -> dict[str, Any]:
    """One episode per seed under `act` (observation -> [-1, 1] action): reward and its terms, route
    completion and infractions per km, with 95 % intervals over the episodes."""
    rows = []
    for seed in seeds:
        try:
            obs, _ = env.reset(options={"episode_seed": seed})
        except HandoverNotReached as ended:  # as eval-drive scores it: nothing driven, nothing earned
            rows.append({"reward": 0.0, **dict.fromkeys(TERMS, 0.0), **ended.result.record()})
            continue
        done, total = False, 0.0
        info: dict[str, Any] = {}
        while not done:
            obs, reward, terminated, truncated, info = env.step(np.asarray(act(obs), np.float32))
            total += reward
            done = terminated or truncated
        rows.append({"reward": total, **{t: info[f"sum_{t}"] for t in TERMS}, **info["episode_result"]})
    km = sum(r["distance_m"] for r in rows) / 1000.0
    rewards = np.array([r["reward"] for r in rows])
    return {
        "episodes": rows,
        "reward_mean": float(rewards.mean()),
        "reward_ci": mean_interval([rewards.tolist()]),
        **{f"{t}_mean": float(np.mean([r[t] for r in rows])) for t in TERMS},
        "route_completion_mean": float(np.mean([r["route_completion"] for r in rows])),
        # per km of no distance is undefined: None (JSON has no inf), as the drive table writes it
        "infractions_per_km_mean": sum(r["collision"] or r["offroad"] for r in rows) / km if km else None,
        **drive_intervals([rows]),
    }


def _algo(name: Algo) -> Any:
    from stable_baselines3 import DDPG, TD3

    return TD3 if name == "td3" else DDPG


def _agent(config: RlConfig, env: Any, out: Path, device: torch.device) -> Any:
    from stable_baselines3.common.noise import NormalActionNoise

    width = env.action_space.shape[0]
    noise = NormalActionNoise(np.zeros(width), config.noise_sigma * np.ones(width))
    return _algo(config.algo)(
        "MlpPolicy", env, learning_rate=config.learning_rate, buffer_size=config.buffer_size,
        learning_starts=0, batch_size=config.batch_size, action_noise=noise, seed=config.seed,
        policy_kwargs={"net_arch": list(config.hidden)}, tensorboard_log=_tensorboard(out), device=device,
        gamma=GAMMA, **_buffer(config),
    )  # fmt: skip


def _buffer(config: RlConfig) -> dict[str, Any]:
    """SB3's own replay buffer for the paper's setting; the scaled n-step one otherwise."""
    if config.reward_scale == 1.0 and config.n_steps == 1:
        return {}
    from karnet_models.experiment.replay import ScaledReplayBuffer

    kwargs = {"n_steps": config.n_steps, "gamma": GAMMA, "reward_scale": config.reward_scale}
    return {"replay_buffer_class": ScaledReplayBuffer, "replay_buffer_kwargs": kwargs}


def _imitate(
    model: Any,
    env: DriveEnv,
    teacher: WaypointPolicy,
    config: RlConfig,
    pairs: tuple[list[Vector], list[Vector]],
) -> None:
    """Teach the actor the teacher's actions: on the train split of the teacher's dataset (its windows'
    features, the teacher's output for the route's command, FOLLOW) and on the states the teacher drives
    to in the environment, whose transitions also fill the replay buffer."""
    observations, actions = pairs
    driven = _drive(
        model, env, lambda: unscaled_action(*teacher.plan(env.observation)).astype(np.float32), config
    )
    observations += driven[0]
    actions += driven[1]
    device = model.device
    x = torch.as_tensor(np.stack(observations), device=device)
    y = torch.as_tensor(np.clip(np.stack(actions), -0.999, 0.999), device=device)  # inside tanh's range
    actor, rng = model.actor, np.random.default_rng(config.seed)
    for _ in range(config.imitation_epochs):
        for batch in np.array_split(rng.permutation(len(x)), max(len(x) // config.batch_size, 1)):
            loss = torch.nn.functional.mse_loss(actor(x[batch]), y[batch])
            actor.optimizer.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            actor.optimizer.step()
    model.actor_target.load_state_dict(actor.state_dict())
    log.info("actor imitation loss %.4f on %d samples", loss.item(), len(x))


def _start_residual(model: Any, env: ResidualAction, config: RlConfig) -> None:
    """A residual agent starts at a zero correction (the actor's last layer zeroed: tanh(0) = 0), so it
    begins as the imitation policy; the replay buffer's first transitions are that policy's drives."""
    zero = env.zero()
    _drive(model, env, lambda: zero, config)
    for actor in (model.actor, model.actor_target):
        last = [m for m in actor.mu if isinstance(m, torch.nn.Linear)][-1]
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)


def _drive(
    model: Any, env: DriveEnv | ResidualAction, act: Callable[[], Vector], config: RlConfig
) -> tuple[list[Vector], list[Vector]]:
    """`config.imitation_steps` steps of `act` (the env's current state -> its action) from a reset at the
    run's seed, their transitions added to the replay buffer: (observations, actions)."""
    observations, actions = [], []
    obs, _ = env.reset(seed=config.seed)
    pending: list[tuple[Vector, Vector, Vector, float, bool, dict[str, Any]]] = []
    for _ in range(config.imitation_steps):
        action = act()
        nxt, reward, terminated, truncated, info = env.step(action)
        pending.append((obs, nxt, action, float(reward), terminated, info))
        # the buffer stores a transition per training env at a time (a last incomplete group is left out)
        if len(pending) == config.envs:
            _add(model.replay_buffer, pending)
            pending = []
        observations.append(obs)
        actions.append(action)
        obs = env.reset()[0] if terminated or truncated else nxt
    return observations, actions


def _add(buffer: Any, rows: list[tuple[Vector, Vector, Vector, float, bool, dict[str, Any]]]) -> None:
    """Transitions of one environment, added as one step of `len(rows)` environments. Each is its own
    one-step piece: the buffer's columns are environments, so consecutive steps of one drive spread over
    them must not be chained into n-step returns; a transition that did not end its episode is stored
    as ended by a time limit (n-step sampling stops there, its target bootstraps from its own next
    observation), one that did is a real end."""
    obs, nxt, action, reward, terminated, _ = zip(*rows, strict=True)
    ended = [{"TimeLimit.truncated": not t} for t in terminated]
    buffer.add(np.stack(obs), np.stack(nxt), np.stack(action), np.array(reward), np.ones(len(rows)), ended)


def _cut_at_checkpoint(buffer: Any) -> None:
    """A resumed run starts new episodes: the checkpoint's last transitions, whose episodes are not
    continued, are marked ended by a time limit so no n-step return runs into the next episode."""
    last = (buffer.pos - 1) % buffer.buffer_size
    if buffer.full or buffer.pos > 0:
        buffer.timeouts[last] = np.logical_or(buffer.timeouts[last], np.logical_not(buffer.dones[last]))
        buffer.dones[last] = True


@torch.no_grad()
def _dataset_pairs(net: WaypointNet, run: RunConfig, out: Path) -> tuple[list[Vector], list[Vector]]:
    """(z-scored features, the teacher's action for FOLLOW) of every train window of its dataset."""
    dataset, normaliser = open_dataset(run.data.path), run.data.normaliser
    index = FrameIndex(dataset, normaliser.state, targets=True)
    train = split_set(
        net, dataset, "train", window=run.train.window, normaliser=normaliser, index=index, cache_dir=out
    )
    features = train.features.to(net.feature_mean.device)
    z = ((features - net.feature_mean) / net.feature_std).cpu().numpy().astype(np.float32)
    waypoints, speed = net(
        features, torch.full((len(features),), int(Command.FOLLOW), device=features.device)
    )
    actions = [
        unscaled_action(w, float(v)).astype(np.float32)
        for w, v in zip(waypoints.cpu().numpy(), speed.cpu(), strict=True)
    ]
    return list(z), actions


def _callbacks(
    config: RlConfig, out: Path, rngs: Callable[[], list[dict[str, Any]]], progress: Progress | None
) -> Any:
    from stable_baselines3.common.callbacks import BaseCallback

    class Steps(BaseCallback):
        """Holds the actor still for the critic's warm-up, checkpoints, reports progress."""

        def _on_step(self) -> bool:
            model: Any = self.model  # TD3 or DDPG: an actor and a replay buffer
            done = self.num_timesteps  # every environment's steps: `envs` a call
            # no gradient reaches a frozen actor (SB3 resets learning rates itself before each update)
            model.actor.requires_grad_(done >= config.critic_warmup)
            if done // config.checkpoint_every > (done - model.n_envs) // config.checkpoint_every:
                model.save(out / "last.zip")
                model.save_replay_buffer(out / "replay.pkl")
                write_text_atomically(out / ENV_RNG_FILE, json.dumps(rngs()) + "\n")
                write_text_atomically(out / AGENT_FILE, _agent_json(config))  # beside the checkpoint
            if progress is not None:
                progress(done, config.steps)
            return True

    return Steps()


def _tensorboard(out: Path) -> str | None:
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return None
    return str(out / "tb")


def _sb3_version() -> str:
    import stable_baselines3

    return str(stable_baselines3.__version__)
