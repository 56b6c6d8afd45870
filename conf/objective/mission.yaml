# @package env
# The mission as the task defines it: running out of time is a failed mission
# (terminated, nothing to bootstrap), success pays what the arrived swarm would collect
# up to the horizon, turning costs energy, and the critic sees the time left.
# docs/environment.md ("Rewards", "Termination and truncation"); measured in docs/results/mission-objective.md.
timeout: terminate
absorbing_success: true
r_energy: 0.5
observe_time: true
