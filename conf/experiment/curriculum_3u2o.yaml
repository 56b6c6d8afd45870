# @package _global_
# Stage 1 of a curriculum over swarm sizes, and the set critic against the flat one on 3U2O: the
# 3U2O preset with the set encoders for the actor and the centralised critic (networks that fit any
# swarm size), half a gradient step per episode (the faster setting of docs/performance.md's
# "Wall time to 90 % success"), 3 seeds. Stage 2 (curriculum_5u3o) starts from these runs.
#   code-train -m +experiment=curriculum_3u2o hydra/launcher=local_parallel
# The flat critic's arm:
#   code-train -m +preset=3u2o algo.actor_encoder=set algo.updates_per_episode=0.5 seed=0,1,2
defaults:
  - /preset: 3u2o

hydra:
  sweeper:
    params:
      seed: 0,1,2
  sweep:
    dir: runs/curriculum
    subdir: 3u2o/seed${seed}

algo:
  actor_encoder: set
  critic_encoder: set
  updates_per_episode: 0.5
train:
  progress: false
