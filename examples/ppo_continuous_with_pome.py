"""PPO with POME advantages on Pendulum: a single-file example in the style of CleanRL's
ppo_continuous_action.py.

The learner is CleanRL's continuous-action PPO: separate 64-64 tanh actor and critic, a
diagonal Gaussian policy with a state-independent log-std, ppo2's clipped value loss and 10
epochs per rollout. As in examples/ppo_with_pome.py, the one change is where the advantages
come from: the envs are wrapped in :class:`wrappers.PomeVectorWrapper`, the rollout loop hands
it the values it already computed (``envs.provide_values(value)``) before each ``envs.step``,
and after the rollout the wrapper's ``info["pome"]["advantages"]`` and ``["returns"]`` replace
the usual GAE. ``--target model_free`` turns that into plain GAE (PPO), ``--target
model_based`` into the paper's model-based PPO.

    python examples/ppo_continuous_with_pome.py --total-timesteps 200000 --alpha 0.1
    python examples/ppo_continuous_with_pome.py --env-id HalfCheetah-v4

The policy samples from an unbounded Normal; the sampled action is what PPO stores and scores
(log-prob, ratio), while the env gets it clipped to the action space's bounds, so the wrapper
records, and its dynamics model learns from, the action that was actually executed.

To stay short this example does not normalise observations or rewards. On MuJoCo you would
(CleanRL wraps the envs in gymnasium's ``NormalizeObservation`` / ``NormalizeReward``);
``pome run --preset mujoco-pome`` does, with one set of statistics per rollout so that the
policy, the critic and the dynamics model see the same observations within it.

Only ``wrappers`` (plus torch, numpy and gymnasium) is imported: this is how any PPO loop
would use the wrapper.
"""

from __future__ import annotations

import argparse
import dataclasses
import random
import time
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import torch
from torch import nn
from torch.distributions.normal import Normal

from wrappers import TARGETS, PomeVectorWrapper


@dataclass
class Args:
    seed: int = 1
    """seed of the experiment (torch, numpy, the envs and the wrapper)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    torch_threads: int = 1
    """torch CPU threads (a 64-64 MLP is fastest on one)"""
    env_id: str = "Pendulum-v1"
    """the id of the environment (a Box action space)"""
    total_timesteps: int = 100_000
    """total timesteps of the experiment"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer"""
    num_envs: int = 4
    """the number of parallel game environments"""
    num_steps: int = 512
    """the number of steps to run in each environment per policy rollout"""
    anneal_lr: bool = True
    """toggle learning rate annealing for policy and value networks"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    num_minibatches: int = 32
    """the number of mini-batches"""
    update_epochs: int = 10
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """toggles advantages normalization"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = True
    """toggles whether or not to use a clipped loss for the value function"""
    ent_coef: float = 0.0
    """coefficient of the entropy"""
    vf_coef: float = 0.5
    """coefficient of the value function"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    target: str = "pome"
    """the advantage target: pome, model_free (plain GAE) or model_based"""
    alpha: float = 0.1
    """POME's exploration coefficient alpha (its start value when annealed)"""
    anneal_alpha: bool = True
    """linearly anneal alpha to 0 over training, as the paper's POME-decay does"""
    model_lr: float = 1e-3
    """learning rate of the wrapper's dynamics model (annealed with --anneal-lr)"""
    model_epochs: int = 4
    """passes over each rollout when training the dynamics model"""
    print_every: int = 10
    """print a progress line every this many iterations"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size (computed in runtime)"""
    minibatch_size: int = 0
    """the mini-batch size (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, envs: gym.vector.VectorEnv) -> None:
        super().__init__()
        obs_dim = int(np.prod(envs.single_observation_space.shape))
        action_dim = int(np.prod(envs.single_action_space.shape))
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, action_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, action_dim))

    def get_value(self, x: torch.Tensor) -> torch.Tensor:
        return self.critic(x)

    def get_action_and_value(
        self, x: torch.Tensor, action: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        action_mean = self.actor_mean(x)
        action_std = torch.exp(self.actor_logstd.expand_as(action_mean))
        probs = Normal(action_mean, action_std)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def masked_mean(x: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The mean of ``x`` over the samples with weight 1 (the wrapper's ``valid``)."""
    return (x * weights).sum() / weights.sum().clamp_min(1.0)


def train(args: Args) -> list[float]:
    """Runs PPO with the wrapper's advantages; returns the returns of all finished episodes."""
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = max(1, args.total_timesteps // args.batch_size)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cpu")

    # env setup: SAME_STEP autoreset, so every step of the stream is a real transition
    envs = gym.make_vec(
        args.env_id,
        num_envs=args.num_envs,
        vectorization_mode="sync",
        vector_kwargs={"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP},
    )
    action_space = envs.single_action_space
    assert isinstance(action_space, gym.spaces.Box), "continuous (Box) actions only"
    low, high = action_space.low, action_space.high
    agent = Agent(envs).to(device)
    optimizer = torch.optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    envs = PomeVectorWrapper(
        envs,
        value_fn=lambda obs: agent.get_value(obs),
        num_steps=args.num_steps,
        gamma=args.gamma,
        gae_lambda=args.gae_lambda,
        alpha=args.alpha,
        target=args.target,
        model_lr=args.model_lr,
        model_epochs=args.model_epochs,
        device=device,
        seed=args.seed,
    )
    envs.action_space.seed(args.seed)

    # ALGO Logic: Storage setup
    obs = torch.zeros((args.num_steps, args.num_envs, *envs.single_observation_space.shape))
    actions = torch.zeros((args.num_steps, args.num_envs, *action_space.shape))
    logprobs = torch.zeros((args.num_steps, args.num_envs))
    values = torch.zeros((args.num_steps, args.num_envs))

    # episode statistics, counted from the SAME_STEP stream
    episode_returns: list[float] = []
    running_return = np.zeros(args.num_envs, dtype=np.float64)

    # TRY NOT TO MODIFY: start the game
    global_step = 0
    start_time = time.time()
    next_obs, _ = envs.reset(seed=args.seed)
    next_obs = torch.tensor(next_obs, dtype=torch.float32, device=device)

    for iteration in range(1, args.num_iterations + 1):
        # Annealing the rate if instructed to do so.
        frac = 1.0 - (iteration - 1.0) / args.num_iterations
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
            envs.model_lr = frac * args.model_lr
        if args.anneal_alpha:
            envs.alpha = frac * args.alpha

        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs

            # ALGO LOGIC: action logic
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            # PPO keeps the sampled, unclipped action: its log-prob is what the ratio uses
            actions[step] = action
            logprobs[step] = logprob

            # hand V(s_t) over so the wrapper does not evaluate it again, then step with the
            # action clipped to the bounds: the wrapper records the clipped action, so its
            # dynamics model learns from the action the env actually executed
            envs.provide_values(value)
            executed = np.clip(action.cpu().numpy(), low, high)
            next_obs, reward, terminations, truncations, infos = envs.step(executed)
            next_obs = torch.tensor(next_obs, dtype=torch.float32, device=device)

            # SAME_STEP autoreset: the reward of a done step is the last of its episode
            running_return += reward
            for i in np.flatnonzero(np.logical_or(terminations, truncations)):
                episode_returns.append(float(running_return[i]))
                running_return[i] = 0.0

        # the wrapper's advantages (POME, GAE or model-based) replace our own GAE
        pome = infos["pome"]
        advantages = torch.as_tensor(pome["advantages"], device=device)
        returns = torch.as_tensor(pome["returns"], device=device)
        valid = torch.as_tensor(pome["valid"], device=device).float()

        # flatten the batch
        b_obs = obs.reshape((-1, *envs.single_observation_space.shape))
        b_logprobs = logprobs.reshape(-1)
        b_actions = actions.reshape((-1, *action_space.shape))
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        b_values = values.reshape(-1)
        b_valid = valid.reshape(-1)

        # Optimizing the policy and value network
        b_inds = np.arange(args.batch_size)
        clipfracs = []
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, args.batch_size, args.minibatch_size):
                end = start + args.minibatch_size
                mb_inds = b_inds[start:end]
                mb_valid = b_valid[mb_inds]

                _, newlogprob, entropy, newvalue = agent.get_action_and_value(
                    b_obs[mb_inds], b_actions[mb_inds]
                )
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()

                with torch.no_grad():
                    # calculate approx_kl http://joschu.net/blog/kl-approx.html
                    approx_kl = masked_mean((ratio - 1) - logratio, mb_valid)
                    clipfracs += [
                        masked_mean(((ratio - 1.0).abs() > args.clip_coef).float(), mb_valid).item()
                    ]

                mb_advantages = b_advantages[mb_inds]
                if args.norm_adv:
                    mean = masked_mean(mb_advantages, mb_valid)
                    std = masked_mean((mb_advantages - mean) ** 2, mb_valid).sqrt()
                    mb_advantages = (mb_advantages - mean) / (std + 1e-8)

                # Policy loss
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(
                    ratio, 1 - args.clip_coef, 1 + args.clip_coef
                )
                pg_loss = masked_mean(torch.max(pg_loss1, pg_loss2), mb_valid)

                # Value loss
                newvalue = newvalue.view(-1)
                if args.clip_vloss:
                    v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2
                    v_clipped = b_values[mb_inds] + torch.clamp(
                        newvalue - b_values[mb_inds], -args.clip_coef, args.clip_coef
                    )
                    v_loss_clipped = (v_clipped - b_returns[mb_inds]) ** 2
                    v_loss_max = torch.max(v_loss_unclipped, v_loss_clipped)
                    v_loss = 0.5 * masked_mean(v_loss_max, mb_valid)
                else:
                    v_loss = 0.5 * masked_mean((newvalue - b_returns[mb_inds]) ** 2, mb_valid)

                entropy_loss = masked_mean(entropy, mb_valid)
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef

                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()

        if iteration % args.print_every == 0 or iteration == args.num_iterations:
            recent = np.mean(episode_returns[-20:]) if episode_returns else float("nan")
            sps = int(global_step / (time.time() - start_time))
            print(
                f"global_step={global_step} episodes={len(episode_returns)} "
                f"mean_return_20={recent:.1f} SPS={sps} approx_kl={approx_kl.item():.4f} "
                f"clipfrac={np.mean(clipfracs):.3f} model_loss={pome['model_loss']:.2e} "
                f"discrepancy_median={pome['discrepancy_median']:.3f} alpha={pome['alpha']:.3f}",
                flush=True,
            )

    envs.close()
    final = np.mean(episode_returns[-20:]) if episode_returns else float("nan")
    print(
        f"final: target={args.target} global_step={global_step} episodes={len(episode_returns)} "
        f"mean_last_20={final:.1f} seconds={time.time() - start_time:.1f}",
        flush=True,
    )
    return episode_returns


def parse_args(argv: list[str] | None = None) -> Args:
    """``--flag-name`` for every field of :class:`Args` (booleans take ``--no-flag-name``)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    defaults = Args()
    for field in dataclasses.fields(Args):
        if field.name in ("batch_size", "minibatch_size", "num_iterations"):
            continue
        default = getattr(defaults, field.name)
        flag = "--" + field.name.replace("_", "-")
        if isinstance(default, bool):
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=default)
        elif field.name == "target":
            parser.add_argument(flag, choices=TARGETS, default=default)
        else:
            parser.add_argument(flag, type=type(default), default=default)
    return Args(**vars(parser.parse_args(argv)))


if __name__ == "__main__":
    train(parse_args())
