"""The crl_cbam algorithm: `params` (its hyperparameters, torch-free) and `trainer` (torch)."""
