# @package _global_
# Table 1 under the mission objective: every algorithm of the registry on the same inputs
# and the same tuning rule (conf/tuning/shared.yaml), the default learner, 3 seeds.
# One sweep per scenario keeps each within about two hours on a 2-core machine:
#   code-train -m +experiment=comparison env=2u1o hydra/launcher=local_parallel
#   code-train -m +experiment=comparison env=3u2o reward=ave hydra/launcher=local_parallel
#   code-report runs/comparison/2u1o-ave runs/comparison/2u1o-min
# The labelled protocol with exits as costly as collisions (conf/objective/mission_exit.yaml):
#   code-train -m +experiment=comparison objective=mission_exit env=3u2o reward=ave hydra/launcher=local_parallel \
#       'hydra.sweep.dir=runs/comparison_exit/${env.name}-${reward}'
# The learners fly without the one-step shield (train.shield=false): the shield rewrites
# unsafe actions whatever the policy, so it would hide the differences being measured.
# Budget: 3000 episodes, exploration annealed over the first 2000, one gradient step per
# episode for every learner (COMA, MAPPO, IPPO: on their fresh batches).
hydra:
  sweeper:
    params:
      algo: code,naive_default,maddpg,matd3,vdn,iql,shapley,coma,mappo,ippo
      env: 2u1o,3u2o
      reward: ave,min
      seed: 0,1,2
  sweep:
    dir: runs/comparison/${env.name}-${reward}
    subdir: ${algo.name}/seed${seed}-${code_config_hash:}

train:
  episodes: 3000
  shield: false
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
exploration:
  anneal_episodes: 2000
