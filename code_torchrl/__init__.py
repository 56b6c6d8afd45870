"""code-torchrl: CoDe — cooperative, decentralised collision avoidance for small UAV swarms — on TorchRL.

Sub-packages: ``code_torchrl.envs`` (the swarm environment), ``code_torchrl.losses``
(credit-assignment objectives), ``code_torchrl.models`` (actors, exploration, critics),
``code_torchrl.algorithms`` (one typed config per algorithm, building its learner); the Hydra
applications are ``code_torchrl.train`` (``code-train``), ``code_torchrl.evaluate``
(``code-eval``) and ``code_torchrl.report`` (``code-report``).
"""

__version__ = "0.1.0"
