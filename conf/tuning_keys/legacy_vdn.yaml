# tuning=legacy for algo=vdn: FACMAC's optimiser settings (Adam lr 1e-3 for both networks,
# gradient clip 0.5, action penalty 1e-3 * mu^2) and a critic on the raw observation
actor_lr: 1.0e-3
critic_lr: 1.0e-3
grad_clip: 0.5
action_penalty: 1.0e-3
critic_features: raw
