# @package _global_
# First comparison of the algorithms at one budget (2U1O, r_ave, 3 seeds), beside CoDe's
# runs from +experiment=code_targets (same budget and seeds):
#   code-train -m +experiment=compare_2u1o hydra/launcher=local_parallel
#   code-report runs/results
# The paper's objective (objective=paper): the setting of the results docs/results/history.md reports for it.
# and the paper's learner: no target actor, one critic, no target smoothing (conf/learner/paper.yaml).
# Every algorithm with the shared inputs and tuning (conf/tuning/shared.yaml); add tuning=legacy for the
# per-algorithm settings of the runs docs/results/history.md reports.
defaults:
  - override /objective: paper
  - override /learner: paper

hydra:
  sweeper:
    params:
      algo: naive_default,maddpg,vdn,iql,shapley,coma
      seed: 0,1,2
  sweep:
    dir: runs/results
    # <algo>-<actor update> beside code_targets' runs; algorithms without algo.actor_update: <algo>-dpg
    subdir: ${env.name}-${reward}/${algo.name}-${oc.select:algo.actor_update,dpg}/seed${seed}-${code_config_hash:}

train:
  episodes: 1500
  eval_every: 250
  checkpoint_every: 500
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
