# @package _global_
# What the actor learns from the one-step shield it trains through (docs/results/shield-feedback.md):
# the 3U2O preset with the set actor and half a gradient step per episode, 3 seeds, one arm per
# command; each configuration gets its own folder (the config hash), so the arms never mix.
#   code-train -m +experiment=shield_feedback                                   # the shield alone
#   code-train -m +experiment=shield_feedback train.shield_penalty=5            # the post-posed shield
#   code-train -m +experiment=shield_feedback algo.shield_imitation=1           # imitation of its corrections
#   code-train -m +experiment=shield_feedback train.shield_buffer=5 algo.shield_imitation=1
#   code-train -m +experiment=shield_feedback train.shield_anneal_episodes=4000  # annealed out of training
#   code-train -m +experiment=shield_feedback train.margin_shaping=2            # potential-based shaping
# then, on validation episodes no run has seen:
#   python bench/shield.py runs/shield_feedback/<hash>/seed*/checkpoint.pt --seed 30000000 --episodes 200
defaults:
  - /preset: 3u2o

hydra:
  sweeper:
    params:
      seed: 11,12,13
  sweep:
    dir: runs/shield_feedback
    subdir: ${code_config_hash:}/seed${seed}

algo:
  actor_encoder: set
  updates_per_episode: 0.5
train:
  progress: false
  keep_buffer: false
