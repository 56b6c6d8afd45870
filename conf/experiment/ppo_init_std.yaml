# @package _global_
# MAPPO's and IPPO's initial policy spread (algo.init_std), searched on 2U1O with tuning seeds
# that no reported result uses (10-12), at the default budget (3000 episodes):
#   code-train -m +experiment=ppo_init_std hydra/launcher=local_parallel
#   code-report runs/ppo_init_std/2u1o-ave
# The value with the highest mean validation success is the one the comparison runs with
# (docs/results/comparisons.md, "MAPPO and IPPO").
hydra:
  sweeper:
    params:
      algo: mappo,ippo
      algo.init_std: 0.1,0.2,0.3,0.5
      seed: 10,11,12
  sweep:
    dir: runs/ppo_init_std/${env.name}-${reward}
    subdir: ${algo.name}/std${algo.init_std}/seed${seed}-${code_config_hash:}

train:
  keep_buffer: false
  progress: false
