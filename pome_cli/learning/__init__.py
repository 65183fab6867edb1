"""The PPO learner and its networks.

`agents` builds the actor-critic networks, `ppo_loss` is the clipped-surrogate loss as a pure
fp32 function, `sampling` draws actions from the policy with an explicit generator, and
`learner` holds the `Trainer` whose loop is the paper's Algorithm 1 (collect a rollout through
`wrappers.PomeVectorWrapper`, take its advantages, update, log, checkpoint), with its small
parts: the rollout's buffers (`rollout`), the host↔device copies of an env step (`transfer`),
the update's minibatch gathers (`minibatch`), the finished games' bookkeeping (`episodes`) and
the phase timer (`timing`). `evaluate` plays a checkpoint. May import `pome_cli.envs`,
`pome_cli.runs` and `wrappers`; never the experiments or the CLI.
"""
