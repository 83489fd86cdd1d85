"""What a run stores (policies, checkpoints, episodes, pictures, exports): their kinds, and
writing and finding them."""
