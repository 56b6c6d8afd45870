# @package _global_
# COMA (Foerster et al. 2018, pymarl's learner) on discretised headings, trained on-policy:
# every collected batch is used once, right away (no replay buffer).
#
# Bins: the paper samples "ten actions from [-90, 90] degrees"; linspace(-90, 90, 10) has no
# 0 degrees, so a UAV could never fly straight. We use 11 bins with centres
# linspace(-1, 1, 11) * max_turn (18 degree steps, 0 included).
#
# Exploration: pymarl's - sample from (1 - eps) softmax(logits) + eps / U, eps annealed
# from 0.5 to 0.01 (pymarl: over 100k steps; here 2000 episodes), per episode as for the
# other algorithms. The loss evaluates the same eps-mixed policy.
#
# pymarl defaults: 8 episodes a batch, lr 5e-4 (pymarl: RMSprop, here Adam as everywhere),
# TD(lambda = 0.8), gradient clip 10, hard target copy every 200 critic steps. pymarl
# takes one critic step per time step of the batch (about T = 40 here); we take one per
# batch, so 200 pymarl steps correspond to about 5 of ours.
defaults:
  - coma_schema@algo  # code_torchrl/algorithms/coma.py
  - _self_

algo:
  target_update_every: 5
  actor_lr: 5.0e-4
  critic_lr: 5.0e-4
  grad_clip: 10.0
  entropy_coef: 0.0
train:
  num_envs: 8
exploration:
  eps_start: 0.5
  eps_end: 0.01
  anneal_episodes: 2000
