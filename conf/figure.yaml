# Trajectory figure (paper Fig. 6): one seeded scenario, policies side by side.
# Run: code-figure (or python -m code_torchrl.figures). Schema: code_torchrl/evaluate.py (FigureConfig).
defaults:
  - figure_schema
  - env: 3u2o
  - _self_

policies: [e2coop, straight]   # planner names or checkpoint paths
reward: ave
seed: 20240000                 # the scenario (same seed = same scenario for every policy)
times: [5, 10, 15]             # seconds; one column each
gif: true
fps: 4
zoom: true                     # crop to the region the episode uses (false: whole arena)
threads: 1
device: cpu
out_dir: ${hydra:runtime.output_dir}

planners:
  e2coop: {variant: authors, particles: 200, iterations: 100, n_points: 20, collision_weight: 1.0}

hydra:
  run:
    dir: runs/figures/${env.name}-seed${seed}
  job:
    chdir: false
  help:
    app_name: code-figure
    template: |
      ${hydra.help.header}
      == Configuration groups ==
      Compose your configuration from those groups (group=option)

      env: ${code_group_options:env}

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG

      ${hydra.help.footer}
