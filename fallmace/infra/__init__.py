"""Layer 0: infrastructure with no physics (storage, sharding, distributed runs, the compilation cache, CLI, plots)."""
