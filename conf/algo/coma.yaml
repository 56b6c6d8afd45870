# @package _global_
# COMA (Foerster et al. 2018, pymarl's learner) on discretised headings, trained on-policy:
# every collected batch is used right away, then dropped (no replay buffer).
#
# Bins: the paper samples "ten actions from [-90, 90] degrees"; linspace(-90, 90, 10) has no
# 0 degrees, so a UAV could never fly straight. We use 11 bins with centres
# linspace(-1, 1, 11) * max_turn (18 degree steps, 0 included).
#
# Exploration: pymarl's - sample from (1 - eps) softmax(logits) + eps / U, eps annealed
# from 0.5 to 0.01 (pymarl: over 100k steps; here 2000 episodes), per episode as for the
# other algorithms. The loss evaluates the same eps-mixed policy.
#
# pymarl's 8 episodes a batch. Gradient steps: as many critic steps per collected episode as
# the off-policy learners take (algo.updates_per_episode, each a pass over the fresh batch),
# one actor step per batch (algo.actor_updates); pymarl takes one critic step per time step
# of the batch and one actor step. Learning rates and clip are the shared ones; pymarl's
# (5e-4, one update per batch) are tuning=legacy's (conf/tuning_keys/legacy_coma.yaml).
#
# Critic: pymarl's, one output per bin of the agent's own heading (algo.critic_own_action=heads);
# algo.critic_own_action=input takes that heading as an input instead (docs/training.md, "COMA").
defaults:
  - coma_schema@algo  # code_torchrl/algorithms/coma.py
  - _self_

train:
  num_envs: 8
exploration:
  eps_start: 0.5
  eps_end: 0.01
  anneal_episodes: 2000
