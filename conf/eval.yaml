# code-eval: Table 2 metrics for planners and trained checkpoints on the same seeded episodes.
# Schema: code_torchrl/evaluate.py (EvalConfig).
defaults:
  - eval_schema
  - env: 3u2o
  - objective: mission   # the rewards of the episodes reported (conf/objective/)
  - override hydra/job_logging: delayed  # the log file only appears once something is logged
  - _self_

# planner names (e2coop | orca | apf | straight | random) or code-train checkpoint paths
policies: [e2coop, orca, apf, straight]
reward: ave          # ave | min
episodes: 100
seed: 20240000       # chunk c of batch_envs episodes is seeded with seed + c
batch_envs: 1        # episodes simulated side by side; 1 = per-UAV latency of one swarm
threads: 1           # torch.set_num_threads during the evaluation
device: cpu
progress: true
out_dir: ${hydra:runtime.output_dir}

planners:
  e2coop: {variant: authors, particles: 200, iterations: 100, n_points: 20, collision_weight: 1.0}
  apf: {k_att: 1.0, k_rep: 2.0e6, rho0_obstacle: 50.0, rho0_uav: 25.0}
  orca: {time_horizon: 5.0, obstacle_margin: 10.0}

hydra:
  run:
    dir: runs/eval/${env.name}-${reward}
  sweep:
    dir: runs/eval/multirun
    subdir: ${hydra.job.num}
  job:
    chdir: false
  help:
    app_name: code-eval
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      env: ${code_group_options:env}

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
  # nothing is written before the request is checked (results.json records the config)
  output_subdir: null
