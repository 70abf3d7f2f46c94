"""The suites of benchmarks/throughput.py, one module per kind: `envs` (jaxgrid, navix, python
minigrid), `training` (our PPO and PBT), `sb3` (the stable-baselines3 baseline); `base` holds
the configuration, the row record and the registry they share. Importing a suite module
registers its suites."""
