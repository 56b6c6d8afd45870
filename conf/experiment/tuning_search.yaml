# @package _global_
# The tuning search of the comparison: the same small grid for every algorithm, on 2U1O r_ave,
# 1500 episodes (ε over 1000), no shield: the two learning rates at the shared tuning's values
# (5e-4, 1e-3) and at the four corners of halving and doubling each (conf/lr/), five points per
# algorithm, one seed here and three for the reported choice (a point scores its seeds' mean).
#   code-train -m +experiment=tuning_search seed=0,1,2 hydra/launcher=local_parallel     # 150 runs
#   python bench/tuning_choice.py runs/tuning_search --write-tuning conf               # tuning=searched
# The rule, fixed before the runs: an algorithm's score is its mean validation success over the
# last three validations (episodes 1000, 1250, 1500); a point replaces the shared one only when
# its score is higher by more than 0.05 (one seed's noise), and then the best one wins.
hydra:
  sweeper:
    params:
      algo: code,naive_default,maddpg,matd3,vdn,iql,shapley,coma,mappo,ippo
      +lr: shared,half_half,half_double,double_half,double_double
  sweep:
    dir: runs/tuning_search
    subdir: ${env.name}-${reward}/${algo.name}/lr${algo.actor_lr}-${algo.critic_lr}/seed${seed}-${code_config_hash:}

reward: ave
seed: 0
train:
  episodes: 1500
  eval_every: 250
  shield: false
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
exploration:
  anneal_episodes: 1000
