# @package env
# The paper's objective read literally: the 60-step horizon cuts episodes (TD targets
# bootstrap through it), success pays r_target once, turning is free, the critic does
# not see the clock. docs/environment.md ("Rewards", "Termination and truncation").
timeout: truncate
absorbing_success: false
r_energy: 0.0
observe_time: false
