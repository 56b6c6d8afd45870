# @package _global_
# The default tuning: every algorithm on the same terms - the same per-agent input features
# for its actor and every critic (algo.features), learning rates (algo.actor_lr, algo.critic_lr),
# gradient clip (algo.grad_clip) and gradient steps per collected episode
# (algo.updates_per_episode), all from the shared AlgoConfig (code_torchrl/algorithms/base.py).
# The algorithms' own YAML files (conf/algo/) set only what is theirs alone.
