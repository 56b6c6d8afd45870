# @package _global_
# Training on 5U3O itself with part of the swarm exploring: exploration.agent_fraction 1 (every
# UAV explores, the default) against 0.25 (a quarter of the UAVs, drawn per episode), the flat
# actor, 3 seeds; the recipe of the 5U3O runs in docs/results/large-swarms.md ("One set-encoder actor for every
# size"): the shield in training, two updates per episode, energy weight 2, 4000 episodes.
#   code-train -m +experiment=exploration_5u3o hydra/launcher=local_parallel
#   code-report runs/exploration_5u3o
defaults:
  - override /env: 5u3o

hydra:
  sweeper:
    params:
      exploration.agent_fraction: 1.0,0.25
      seed: 0,1,2
  sweep:
    dir: runs/exploration_5u3o
    subdir: ${env.name}-${reward}/agent_fraction${exploration.agent_fraction}/seed${seed}-${code_config_hash:}

env:
  r_energy: 2.0
train:
  episodes: 4000
  shield: true
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
exploration:
  anneal_episodes: 2500
algo:
  updates_per_episode: 2
