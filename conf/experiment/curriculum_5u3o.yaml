# @package _global_
# Stage 2 of the curriculum: 5U3O from stage 1's networks (train.init_from: the 3U2O run of the same
# seed, +experiment=curriculum_3u2o), against the same training from scratch (train.init_from=''):
# set encoders, a quarter of the UAVs exploring (the better arm of exploration_5u3o), the shield,
# energy weight 2, half a gradient step per episode, 2000 episodes (ε over 1000), 3 seeds.
#   code-train -m +experiment=curriculum_5u3o hydra/launcher=local_parallel                      # from 3U2O
#   code-train -m +experiment=curriculum_5u3o train.init_from='' hydra/launcher=local_parallel   # from scratch
defaults:
  - override /env: 5u3o

hydra:
  sweeper:
    params:
      seed: 0,1,2
  sweep:
    dir: runs/curriculum
    subdir: 5u3o/seed${seed}-${code_config_hash:}

env:
  r_energy: 2.0
algo:
  actor_encoder: set
  critic_encoder: set
  updates_per_episode: 0.5
train:
  episodes: 2000
  shield: true
  init_from: runs/curriculum/3u2o/seed${seed}/checkpoint.pt
  progress: false
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
exploration:
  anneal_episodes: 1000
  agent_fraction: 0.25
