"""What a run stores (policies, checkpoints, episodes, pictures, exports): their kinds, writing
and finding them (service), the object store their bytes live in (store), downloads with byte
ranges (downloads), moving older rows' bytes into the store (moving) and pruning (retention)."""
