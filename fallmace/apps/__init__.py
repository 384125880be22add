"""Layer 7: the entry points (train.py, eval.py; console scripts fallmace-train, fallmace-eval)."""
