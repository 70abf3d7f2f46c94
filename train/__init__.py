"""Training: the executor network, PPO, checkpoints, evaluation and the BFS oracle. Imports jaxgrid."""
