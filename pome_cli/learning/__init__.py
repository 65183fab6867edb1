"""The PPO learner and its networks.

`agents` builds the actor-critic networks, `ppo_loss` is the clipped-surrogate loss as a pure
fp32 function, `learner` holds the `Trainer` whose loop is the paper's Algorithm 1 (collect a
rollout through `wrappers.PomeVectorWrapper`, take its advantages, update, log, checkpoint),
and `evaluate` plays a checkpoint. May import `pome_cli.envs`, `pome_cli.runs` and
`wrappers`; never the experiments or the CLI.
"""
