# The Atari protocol of the atari-* presets: a base they build on (`base: _atari`), not a
# preset to run (a name starting with "_" is a base; `pome presets` does not list it).
#
# baselines ppo2's Atari settings with the POME paper's coefficients: 10M agent steps,
# 8 envs x 128 steps, 4 epochs, Adam 2.5e-4 annealed linearly to 0 (eps 1e-5), clip 0.1
# annealed with it, entropy 0.01, c_v = 1 with an unclipped L_v (ppo2 clips it), max grad
# norm 0.5, c_T = 2, FIRE after a lost life, NoFrameskip-v4's episode cap. The paper's
# "mini-batch size is 128x8" is the batch of one update (8 envs x 128 steps = 1024 samples);
# as in ppo2 it is split into 4 minibatches of 256 for each of the 4 epochs.
#
# All of these are the schema's defaults (pome_cli/runs/config.py) except the lines below,
# so only those are written here; tests/data/presets_resolved.json pins what every preset
# resolves to. A preset over this base states its description and its pome.* settings
# (target, and for POME alpha and its schedule), even where they equal the defaults: they
# are what tells the variants apart.
precision: fp32  # the default, stated: bf16 is not yet shown not to cost learning on Atari
env:
  fire_on_life_loss: true  # ppo2's FireResetEnv over EpisodicLifeEnv
ppo:
  clip_schedule: linear  # ppo2's Atari script: cliprange = 0.1·f
