"""The r_maddpg algorithm: `params` (its hyperparameters, torch-free) and `trainer` (torch)."""
