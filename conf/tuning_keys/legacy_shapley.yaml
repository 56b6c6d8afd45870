# tuning=legacy for algo=shapley: SQDDPG's authors' learning rates (policy 1e-4, value 5e-4),
# sampled orderings at every swarm size and a critic on the raw observation
actor_lr: 1.0e-4
critic_lr: 5.0e-4
exact_shapley: false
critic_features: raw
