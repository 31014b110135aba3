"""The paper's experiments (section IV.C), each one command: ``dualm experiment table1``.

Not a role of the service: these drive the coordinator and workers (DualM-Control and "Control
with S and O") and stable-baselines3 (the PPO and TD3 baselines) with the same bundle, terrains
and held-out evaluation, and write the tables and plots under ``results/``.
"""
