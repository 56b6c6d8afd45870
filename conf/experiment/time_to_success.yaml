# @package _global_
# Wall time to 90 % validation success on 3U2O against the environments collected side by side
# (train.num_envs) and the gradient steps per collected episode (algo.updates_per_episode):
# the preset's recipe with the set-encoder actor, 3 seeds, each run stopped at the first validation
# (every 100 episodes) that reaches 90 %, two runs at a time:
#   code-train -m +experiment=time_to_success hydra/launcher=local_parallel
#   code-report runs/time_to_success
defaults:
  - /preset: 3u2o

hydra:
  sweeper:
    params:
      train.num_envs: 4,16,64
      algo.updates_per_episode: 0.5,1,2
      seed: 0,1,2
  sweep:
    dir: runs/time_to_success
    subdir: ${env.name}-${reward}/envs${train.num_envs}-upe${algo.updates_per_episode}/seed${seed}-${code_config_hash:}

algo:
  actor_encoder: set
train:
  stop_at_success: 0.9
  eval_every: 100
  keep_buffer: false  # finished runs are skipped on reruns; their replay buffers only fill the disk
  progress: false
