"""Layer 6: the policy against the DP on the abstract model, and the three controllers on the full robot in MJX."""
