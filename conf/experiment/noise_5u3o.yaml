# @package _global_
# The AR(1) exploration noise on 5U3O: exploration.noise_correlation 0.8 (each UAV holds a turn for
# about five steps) with every UAV exploring, against the default arm of exploration_5u3o (the same
# recipe: flat actor, the shield in training, two updates per episode, energy weight 2, 4000 episodes).
#   code-train -m +experiment=noise_5u3o hydra/launcher=local_parallel
defaults:
  - exploration_5u3o

hydra:
  sweeper:
    params:
      exploration.agent_fraction: 1.0
      exploration.noise_correlation: 0.8
      seed: 0,1,2
  sweep:
    dir: runs/noise_5u3o
    subdir: ${env.name}-${reward}/noise_correlation${exploration.noise_correlation}/seed${seed}-${code_config_hash:}
