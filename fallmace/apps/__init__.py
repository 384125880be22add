"""Layer 7: the entry points, one per command of ``fallmace`` (``apps.main``); train.py and eval.py at the top level
are thin shims over two of them."""
