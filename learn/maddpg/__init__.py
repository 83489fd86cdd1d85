"""The maddpg algorithm: `params` (its hyperparameters, torch-free) and `trainer` (torch)."""
